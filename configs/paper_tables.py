r"""The paper's Tables 1-3 at a 2-core-CPU scale (vgmae_jax.tools.paper_tables).

  python -m vgmae_jax.tools.paper_tables --workdir=/tmp/comparisons        # ~65 min on 2 CPU cores
  python -m vgmae_jax.tools.paper_tables --workdir=/tmp/cmp_quick --quick  # smoke test
  python -m vgmae_jax.tools.paper_tables --workdir=/tmp/cmp_shipped \
      --config=configs/paper_tables.py:shipped  # Tables 1-2, tiny_2frame encoder, ~2 h
  python -m vgmae_jax.tools.paper_tables --config=configs/paper_tables.py \
      --config.pretrain.total_steps=400 --workdir=/tmp/cmp_long     # longer

Every row uses the same code paths as a full-scale run: pretraining through
`train.trainer.train_and_evaluate` (configs/pretrain.py:tiny + `pretrain`
overrides, the same budget for every encoder), readouts through
`readout.trainer.train_and_evaluate` (configs/readout.py:tiny + `readout`
overrides), zero-shot tracking and scoring through `evals.protocols`.
Held-out data:
eval-split synthetic videos (seeds disjoint from training), TAP-Vid metrics at
256x256. Runs resume from `<workdir>/pretrain/*` and `<workdir>/readout/*`,
so a rerun only re-evaluates. Full-scale settings for every row:
docs/readout.md.
"""
import ml_collections

from vgmae_jax import config_files

common = config_files.sibling(__file__, 'common')


def get_config(arg=None):
  """Returns the locked paper-tables config (`quick` for tests)."""
  arg = common.parse_arg(arg, quick=False, shipped=False)
  config = ml_collections.ConfigDict()
  config.seed = 0

  pre = ml_collections.ConfigDict()    # overrides of configs/pretrain.py:tiny
  # The README demo's model and data (configs/pretrain.py:tiny), half its
  # pretraining budget per encoder.
  pre.image_size = 64
  pre.patch_size = 8
  pre.num_gaussians = 64
  pre.mask_ratio = 0.5
  pre.batch_size = 8
  pre.total_steps = 150
  pre.warmup_steps = 15
  pre.lr = 1e-3
  pre.synthetic_resolution = 64
  pre.synthetic_num_train = 256
  pre.eval_num_clips = 8
  config.pretrain = pre

  ro = ml_collections.ConfigDict()     # overrides of configs/readout.py:tiny
  ro.batch_size = 8
  ro.num_tracks = 16
  ro.total_steps = 300
  ro.warmup_steps = 30
  ro.lr = 1e-3
  ro.log_every = 50
  ro.window_start = 'first'            # readout data.window_start
  # Readout training videos; 0 = those of the encoder's pretraining config.
  ro.synthetic_num_train = 0
  config.readout = ro

  ev = ml_collections.ConfigDict()     # held-out synthetic evaluation
  ev.num_videos = 8
  ev.synthetic_num_frames = 24
  ev.synthetic_resolution = 64
  ev.synthetic_num_points = 64
  ev.resolution = 256
  ev.query_mode = 'strided'
  config.eval = ev

  config.base_frames = 8               # frames of the Table 1/2 encoders
  config.frames = (2, 4, 8, 16)        # Table 3 right
  # Table 3 left: which deltas are integrated ('mean', 'color', both, none).
  config.delta_variants = ('mean+color', 'mean', 'color', 'none')
  config.table3_mode = 'finetune'      # the paper's Table 3 is finetuned
  config.short_stride = 2              # Table 3 right: 'Stride = 2' column
  config.random_encoder_row = True     # Table 1 control: no pretraining
  # Readouts per row, seeds config.seed + 0..n-1 (same encoder); n > 1
  # reports mean ± sd and every seed's AJ.
  config.readout_repeats = 1
  config.tables = '1,2,3'
  # A pretrained Video-GMAE checkpoint (.npz + .json, workdir or checkpoint
  # dir; relative paths also resolve from the repository root) used as the
  # Tables 1-2 encoder instead of pretraining one with `pretrain`. Table 1's
  # pixel-MAE is then pretrained with the checkpoint's own recorded config
  # (its data, batch and steps: the same budget), and the checkpoint's
  # held-out PSNR comes from an evaluation-only (0-step) run. '' = none.
  config.base_checkpoint = ''

  if arg.shipped:
    # Tables 1-2 on pretrained/tiny_2frame.npz (docs/checkpoints.md:
    # 2-frame windows, 25k steps, motion emerged). The pixel-MAE baseline
    # gets the same 25k steps on the same 1024 videos. Readouts: 5000 steps
    # on random 2-frame windows of the 24-frame videos. Measured with
    # configs/readout.py:tiny on this encoder (16 held-out videos, zero
    # motion 7.16 AJ): frozen 6.87 at 400 steps, 8.08 at 5000 (8.10 random
    # windows); finetune 5000 steps 7.56 on the first 2 frames of 256 videos
    # (7.30 at lr 3e-4), 8.14 on random windows. Single readout seeds vary
    # by more than the encoders differ (random encoder, 256 videos: 7.74;
    # Video-GMAE frozen on the checkpoint's 1024 videos: 7.37), so every
    # row is read out with 2 seeds (a third adds ~30 min on 2 cores).
    config.base_checkpoint = common.SYNTHETIC_CHECKPOINT
    config.readout_repeats = 2
    ro.total_steps = 5000
    ro.warmup_steps = 100
    ro.log_every = 500
    ro.window_start = 'random'
    ev.num_videos = 16
    config.tables = '1,2'

  if arg.quick:
    pre.image_size = 16
    pre.num_gaussians = 8
    pre.total_steps = 2
    pre.warmup_steps = 1
    pre.synthetic_resolution = 32
    pre.synthetic_num_train = 8
    pre.eval_num_clips = 8
    ro.total_steps = 2
    ro.warmup_steps = 1
    ro.num_tracks = 4
    ro.log_every = 1
    ev.num_videos = 1
    ev.synthetic_num_frames = 6
    ev.synthetic_resolution = 32
    ev.synthetic_num_points = 8
    config.base_frames = 2
    config.frames = (2, 4)
    config.delta_variants = ('mean+color', 'none')
  config.lock()
  return config
