"""TAP-Vid evaluation: metrics (`tapvid_metrics`), readers (`tapvid_datasets`).

`compute_tapvid_metrics` is re-exported here; the readers live in
`vgmae_jax.evals.tapvid_datasets` (numpy-only unless the Kubric reader is used).
"""
from vgmae_jax.evals import tapvid_metrics
from vgmae_jax.evals.tapvid_metrics import average_over_videos
from vgmae_jax.evals.tapvid_metrics import compute_tapvid_metrics
from vgmae_jax.evals.tapvid_metrics import format_metrics
from vgmae_jax.evals.tapvid_metrics import print_metrics
from vgmae_jax.evals import tapvid_datasets
