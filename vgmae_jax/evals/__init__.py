"""Evaluation: TAP-Vid metrics and readers, model loading, the evaluators.

`compute_tapvid_metrics` is re-exported here (importing this package loads
only the metrics and the readers). Modules:
  tapvid_metrics   the reference TAP-Vid metrics (pure numpy)
  tapvid_datasets  readers: DAVIS / Kinetics pickles, Kubric, synthetic
                   (numpy-only unless the Kubric reader is used)
  loading          load_model: a pretrained model without the trainer
  checkpoint_info  what a checkpoint was trained on, matching held-out video
  protocols        trackers, the 'tapvid' / 'paper' protocols, scoring
  result_files     metrics.json / csv / summary, predictions, overlays
  evaluator        `python -m vgmae_jax.evals.evaluator` (the TAP-Vid evaluator)
  post_training    the trainer's after_training hook and --eval_only
"""
from vgmae_jax.evals import tapvid_metrics
from vgmae_jax.evals.tapvid_metrics import average_over_videos
from vgmae_jax.evals.tapvid_metrics import compute_tapvid_metrics
from vgmae_jax.evals.tapvid_metrics import format_metrics
from vgmae_jax.evals.tapvid_metrics import print_metrics
from vgmae_jax.evals import tapvid_datasets
