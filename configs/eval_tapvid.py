r"""Zero-shot tracking evaluation on TAP-Vid (and the synthetic dataset).

Config argument (big_vision style, all optional):
  dataset     synthetic | photos | davis | kinetics | kubric (synthetic)
  protocol    tapvid | paper                                 (tapvid)
  query_mode  strided | first (kubric also: random)          (strided)
  tracker     comma list of zero_shot, zero_motion, readout, (zero_shot,zero_motion)
              lucas_kanade (classical OpenCV LK, extra 'lk')
  runlocal    2 videos, for smoke tests

dataset=photos: held-out real-photo videos (data.photo_sets) of split
--config.photo_split (validation | test; extra = two more selection photos
for models trained on photo pool 'original') and family --config.photo_family:
  rigid       the original videos (default)
  fast        camera and sprites at 5-9 px per frame (256 x 256)
  occluders   3-6 sprites, most entering or leaving the frame
  lighting    smooth global contrast / gain / colour change, moving light
  nonrigid    smoothly deforming sprites
  blur_noise  Gaussian blur and pixel noise
  hard        fast + occluders + lighting + nonrigid
Any photo_* field replaces the family's value (e.g. --config.photo_lighting=0).

Examples:
  # Standard TAP-Vid protocol on held-out synthetic videos:
  python -m vgmae_jax.evals.evaluator --config=configs/eval_tapvid.py:\
dataset=synthetic,protocol=tapvid,query_mode=strided \
      --config.checkpoint=/tmp/tiny --workdir=/tmp/tiny_eval
  # TAP-Vid-DAVIS, the authors' windowed protocol (compare with the paper):
  python -m vgmae_jax.evals.evaluator \
      --config=configs/eval_tapvid.py:dataset=davis,protocol=paper \
      --config.checkpoint=/ckpt/base \
      --config.davis_path=/data/tapvid_davis.pkl --workdir=/tmp/davis_paper

Protocols (docs/tracking.md):
  tapvid  full videos scored at `resolution`^2 (256 x 256, the benchmark),
          queries per `query_mode`, overlapping model windows chained so each
          query is tracked through the whole video forwards and backwards.
  paper   the authors' protocol: non-overlapping k-frame windows (k = the
          model's num_frames), re-queried from ground truth at each window's
          first frame (points visible there), only the first 5 frames of each
          window scored. `query_mode` does not apply (outputs say
          'window_first').

Reference numbers: the paper reports zero-shot AJ 41.3 on
DAVIS and 60.1 on Kinetics under its own protocol ('paper'); the 'tapvid'
protocol is what other trackers report. Runtime on a 2-core CPU: tiny
model, 8 synthetic 24-frame videos, a few minutes (docs/tracking.md).
"""
import ml_collections

from vgmae_jax import config_files
from vgmae_jax.tracking import flow_fit
from vgmae_jax.tracking import zero_shot

common = config_files.sibling(__file__, 'common')


def get_config(arg=None):
  """Returns the locked evaluation config for `arg` (see module docstring)."""
  arg = common.parse_arg(arg, dataset='synthetic', protocol='tapvid',
                         query_mode='strided', tracker='zero_shot,zero_motion',
                         runlocal=False)
  config = ml_collections.ConfigDict()
  # Checkpoint: a checkpoint directory, a training workdir (with
  # checkpoints/), or a flat .npz of params (checkpointing.export_npz).
  config.checkpoint = ''
  config.checkpoint_step = -1          # -1 = newest (checkpoint dirs only)
  config.readout_checkpoint = ''       # readout.trainer workdir (tracker 'readout')
  # Pretraining config ('configs/pretrain.py:tiny') that builds the model
  # when the checkpoint carries none (.npz), or to override the stored one.
  config.pretrain_config = ''

  config.dataset = arg.dataset
  config.davis_path = ''               # tapvid_davis.pkl
  config.kinetics_path = ''            # dir of *_of_*.pkl shards or a glob
  config.kubric_data_dir = ''          # tfds data_dir with movi_e/256x256
  config.kubric_split = 'validation'
  config.synthetic_num_frames = 24     # held-out synthetic videos
  config.synthetic_num_points = 256
  config.synthetic_camera_pan = False
  config.synthetic_texture_scale = 1.0  # texture frequency multiplier
  config.num_videos = -1               # -1 = all (synthetic: 8)
  # Synthetic: eval-split videos synthetic_first_video .. + num_videos - 1
  # (e.g. 100: validation videos disjoint from the reported 0..15).
  config.synthetic_first_video = 0
  # dataset=photos: the real-photo videos (data.photo_sets) of split
  # photo_split ('validation': for choosing, 'extra': two more photos for
  # choosing among models trained on pool 'original', 'test': for
  # reporting; none of their photos is in training), family photo_family,
  # generated at photo_resolution.
  config.photo_split = 'validation'
  common.add_photo_fields(config, split_sizes=False, resolution=256)

  config.protocol = arg.protocol
  config.query_mode = arg.query_mode
  config.resolution = 256              # scoring resolution (TAP-Vid: 256)
  config.paper_score_frames = 5        # 'paper': frames scored per window

  config.trackers = arg.tracker        # comma-separated
  config.top_k = zero_shot.TOP_K       # the paper's tracker settings
  config.tau_vis = zero_shot.TAU_VIS
  config.beta = zero_shot.BETA
  config.flow_source = 'render'        # 'render' (paper) | 'weights'
  config.mask_ratio = 0.0              # the model sees every token
  config.seed = 0                      # masking rng when mask_ratio > 0
  # True: the model sees each window's frames mapped onto its first frame's
  # per-channel mean and spread (not in the paper; docs/tracking.md).
  config.match_lighting = False
  # >0: refit each window's displacements to its frames at test time
  # (tracking/flow_fit.py, not in the paper; docs/motion_fit.md).
  config.fit_steps = 0
  config.fit_lr = flow_fit.DEFAULT_LR  # its Adam rate, pixels per step
  # The fit's speed levers (docs/motion_fit.md, "The fit's options"; the
  # defaults are the plain fit above, one window at a time):
  config.fit_solver = 'adam'           # 'adam' | 'gauss_newton' (IRLS)
  config.fit_schedule = 'constant'     # Adam rate: 'constant' | 'cosine'
  config.fit_coarse_steps = 0          # steps at 1/2 size first
  config.fit_weights_every = 0         # 0: tiled render each step; r: dense
                                       # weights recomputed every r steps
  config.fit_gain = False              # Gauss-Newton: per-pair gain of
                                       # frame t + 1 (lighting changes)
  config.fit_smooth = 0.0              # > 0: blur sigma (model pixels) of
                                       # the frames the fit compares
  config.fit_window_group = 1          # windows predicted + fitted per call
  config.fit_warm_start = False        # start from the previous window's fit

  config.num_overlays = 3              # videos with overlay strip + mp4
  config.overlay_max_points = 32

  if arg.runlocal:
    config.num_videos = 2
    config.synthetic_num_frames = 12
    config.synthetic_num_points = 32
    config.photo_num_frames = 12
    config.photo_num_points = 32
    config.num_overlays = 1
  config.lock()
  return config
