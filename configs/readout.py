r"""Supervised tracking readout on a pretrained encoder (paper section 5).

Config argument (big_vision style, all optional):
  variant   tiny | base | large | authors_large         (tiny)
            authors_large: the architecture of the authors' released
            finetuned checkpoint (ViT-L/16 with their cls token and tables,
            224x224, 16 frames, their readout head); convert it with
            `python -m vgmae_jax.tools.convert_authors` (docs/authors_weights.md)
  mode      frozen | finetune                           (frozen)
  dataset   synthetic | photos | kubric                 (synthetic)
  runlocal  a few steps, for smoke tests

Examples:
  # CPU: frozen readout on a tiny pretraining run (synthetic tracks):
  python -m vgmae_jax.readout.trainer --config=configs/readout.py:tiny \
      --config.init_from=/tmp/tiny --workdir=/tmp/tiny_readout
  # GPU: the paper's finetune setting on Kubric MOVi-E (one A100, 50k steps):
  python -m vgmae_jax.readout.trainer \
      --config=configs/readout.py:base,mode=finetune,dataset=kubric \
      --config.init_from=/ckpt/vgmae_base \
      --config.data.kubric_data_dir=/data/tfds \
      --config.lr=1e-4 --workdir=/runs/base_finetune
  # The paper's learning-rate sweep {5e-5, 1e-4, 3e-4}, best by held-out AJ:
  python -m vgmae_jax.readout.trainer --config=configs/readout.py:base --sweep \
      --config.init_from=/ckpt/vgmae_base --workdir=/runs/base_frozen_sweep

`model` is a copy of the pretraining config's `model` of the same variant
(configs/pretrain.py); when `init_from` is a checkpoint carrying its config,
the encoder fields (variant, image_size, patch_size, num_frames,
time_embedding) must agree with it (a ValueError names the ones that do
not). Speed at tiny scale (64x64, 8 frames, frozen) on 2 CPU cores:
~1.5 steps/s, so the tiny default (400 steps) takes ~5 min; docs/readout.md.
"""
import ml_collections

from vgmae_jax import config_files

common = config_files.sibling(__file__, 'common')
pretrain = config_files.sibling(__file__, 'pretrain')


def get_config(arg=None):
  """Returns the locked readout config for `arg` (see module docstring)."""
  arg = common.parse_arg(arg, variant='tiny', mode='frozen',
                         dataset='synthetic', runlocal=False)
  if arg.mode not in ('frozen', 'finetune'):
    raise ValueError(f"config mode must be frozen|finetune, got {arg.mode!r}")
  if arg.dataset not in ('synthetic', 'photos', 'kubric'):
    raise ValueError(
        f'config dataset must be synthetic|photos|kubric, got {arg.dataset!r}')
  authors = arg.variant == 'authors_large'
  pre = pretrain.get_config('large' if authors else arg.variant)
  config = defaults()
  config.variant = arg.variant
  config.mode = arg.mode
  config.data.dataset = arg.dataset
  config.pretrain_config = f'configs/pretrain.py:{pre.variant}'
  config.model = ml_collections.ConfigDict(pre.model.to_dict())
  if authors:
    _authors_large(config)
  if arg.variant == 'tiny':
    _tiny(config)
  if arg.runlocal:
    e = config.eval
    config.total_steps = 4
    config.log_every = 2
    e.num_videos = 1
    e.synthetic_num_frames = 12
    e.synthetic_num_points = 32
    e.photo_num_frames = 12
    e.photo_num_points = 32
  config.lock()
  return config


def defaults() -> ml_collections.ConfigDict:
  """Every field with its one default: the paper's readout (section 5).

  Stored readout configs that predate a field are read with this value
  (`vgmae_jax.evals.loading.read_stored_readout_config`).
  """
  config = ml_collections.ConfigDict()
  config.variant = 'base'
  config.mode = 'frozen'               # 'frozen' | 'finetune'
  config.seed = 0
  # Pretraining checkpoint: a checkpoint dir, a pretraining workdir (with
  # checkpoints/) or an .npz of params; '' = random encoder (a baseline).
  config.init_from = ''
  # Set by tools.convert_authors: the authors' file and which of its weights
  # (EMA or live) this model holds ('' = trained here).
  config.source_weights = ''
  # Builds the pretraining config for an .npz without a .json sidecar.
  config.pretrain_config = 'configs/pretrain.py:base'
  # The encoder's fields: configs/pretrain.py's `model` of the variant.
  config.model = pretrain.defaults().model
  config.readout = _readout()

  loss = ml_collections.ConfigDict()   # as in the authors' code
  loss.huber_weight = 100.0            # Huber on normalised (x, y)
  loss.huber_delta = 1.0
  loss.occlusion_weight = 0.1          # BCE on the occlusion logit
  config.loss = loss
  config.data = _data()

  # AdamW (paper: wd 5e-2, batch 8, 16 tracks, 50k steps, lr in the sweep).
  config.batch_size = 8
  config.total_steps = 50_000
  config.lr = 1e-4
  config.warmup_steps = 1000
  config.weight_decay = 5e-2
  config.b1 = 0.9
  config.b2 = 0.999
  config.grad_clip = 1.0
  config.sweep_lrs = (5e-5, 1e-4, 3e-4)
  config.on_nonfinite = 'stop'         # 'stop' | 'skip' a non-finite update (finite_guard)
  config.max_nonfinite_skips = 10      # 'skip': consecutive skips before stopping

  config.log_every = 100
  config.checkpoint_every = 5000
  config.keep_checkpoints = 2
  config.eval = _eval()
  return config


def _readout() -> ml_collections.ConfigDict:
  """`config.readout`: the paper's head (models/readout.py)."""
  readout = ml_collections.ConfigDict()
  readout.num_heads = 16               # paper
  readout.fourier_dim = 64             # paper
  readout.fourier_scale = 1.0          # measured (docs/readout.md); module: 10
  readout.position_head = 'absolute'   # | 'offset': query + displacement (models/readout.py)
  readout.num_blocks = 1               # cross-attention + MLP blocks (paper: 1)
  readout.query_token = False          # + the token under the query (models/readout.py)
  readout.frame_tokens = False         # + each output frame's token at the query (models/readout.py)
  # The paper's layout; the authors' CrossAttentionReadout (`authors_large`,
  # models/readout.py docstring) differs in each of these:
  readout.fourier_form = 'gaussian'    # | 'octaves': 2^k pi bands per coordinate
  readout.query_time = 'normalized'    # | 'frames': t as the window's frame index
  readout.query_hidden = 0             # >0: Fourier -> Dense(this) -> Dense(D)
  readout.token_embed = 'frame'        # | 'token': one learnable row per token
  readout.norm_eps = 1e-6              # LayerNorm epsilon (torch default 1e-5)
  readout.mlp_residual = True          # False: x = MLP(x) (no residual, no norm)
  return readout


def _data() -> ml_collections.ConfigDict:
  """`config.data`: the readout's training videos and tracks."""
  data = ml_collections.ConfigDict()
  data.dataset = 'synthetic'           # 'synthetic' | 'photos' | 'kubric'
  data.num_tracks = 16                 # per video (paper)
  # 'random': each query on a random visible frame (what the TAP-Vid
  # protocol's strided queries and chained windows need); 'first': frame 0,
  # the paper's setting, consistent with eval.protocol='paper'.
  data.query_frame = 'random'
  # Which T frames of a source video: 'first' (frames 0..T-1, the paper's
  # Kubric setting) or 'random' (a random T-frame window; Kubric tracks are
  # computed on the first T frames, so there it is 'first' either way).
  # Measured on the 2-frame tiny_2frame encoder (5000 steps, docs/readout.md):
  # frozen 8.08 / 8.10 AJ (first / random), finetune 7.56 / 8.14: the
  # finetuned encoder overfits the first frame pairs. 'random' is the
  # default: evaluation chains windows over every frame of a video.
  data.window_start = 'random'
  data.synthetic_resolution = 256      # source videos (cropped, resized)
  data.synthetic_num_frames = 24
  data.synthetic_num_train = 2000
  data.synthetic_num_points = 256
  data.synthetic_camera_pan = False
  data.synthetic_texture_scale = 1.0  # texture frequency multiplier
  common.add_photo_fields(data, resolution=256)  # 'photos' (photo_sets)
  data.kubric_data_dir = ''            # tfds data_dir with movi_e/256x256
  data.kubric_split = 'train'
  data.kubric_candidate_tracks = 64    # computed per video, then sampled
  # Distorted-box crop: area fraction and aspect ratio (w / h) ranges.
  data.crop = True
  data.crop_area_min = 0.3
  data.crop_area_max = 1.0
  data.crop_aspect_min = 0.5
  data.crop_aspect_max = 2.0
  data.prefetch = 2
  return data


def _eval() -> ml_collections.ConfigDict:
  """`config.eval`: held-out AJ (also the sweep's choice)."""
  evaluation = ml_collections.ConfigDict()
  evaluation.dataset = 'synthetic'     # synthetic | photos | davis | kinetics | kubric
  evaluation.num_videos = 16
  evaluation.protocol = 'tapvid'       # 'tapvid' | 'paper'
  evaluation.query_mode = 'strided'
  evaluation.resolution = 256          # scoring resolution
  evaluation.synthetic_resolution = 256
  evaluation.synthetic_num_frames = 24
  evaluation.synthetic_num_points = 256
  evaluation.synthetic_camera_pan = False
  evaluation.synthetic_texture_scale = 1.0
  evaluation.photo_split = 'validation'  # 'photos': 'validation' | 'extra' | 'test'
  common.add_photo_fields(evaluation, split_sizes=False, resolution=256)
  evaluation.davis_path = ''           # tapvid_davis.pkl
  evaluation.kinetics_path = ''        # dir of TAP-Vid-Kinetics *_of_*.pkl
  evaluation.kubric_data_dir = ''      # tfds data_dir with movi_e/256x256
  evaluation.kubric_split = 'validation'
  evaluation.paper_score_frames = 5
  evaluation.eval_every = 0            # 0 = only at the end
  return evaluation


def _tiny(config: ml_collections.ConfigDict) -> None:
  """`tiny`: a readout of configs/pretrain.py:tiny's encoder on its scenes
  (~5 min on 2 CPU cores, docs/readout.md)."""
  d, e = config.data, config.eval
  d.synthetic_resolution = 64
  d.synthetic_num_train = 256
  # The scenes of configs/pretrain.py:tiny (its encoder is read out here).
  d.synthetic_camera_pan = e.synthetic_camera_pan = True
  d.synthetic_texture_scale = e.synthetic_texture_scale = 0.35
  config.total_steps = 400
  config.warmup_steps = 20
  config.lr = 1e-3
  config.sweep_lrs = (3e-4, 1e-3, 3e-3)
  config.log_every = 20
  config.checkpoint_every = 200
  e.num_videos = 8
  e.synthetic_resolution = 64
  d.photo_resolution = e.photo_resolution = 64  # as pretrain.py:tiny


def _authors_large(config: ml_collections.ConfigDict) -> None:
  """`authors_large`: the model of the authors' `finetune_checkpoint.ckpt`.

  Their finetune script (scripts/launch_finetune_davis_eval.sh with
  configs/gmae_ema.yaml) builds `finetune_vit_large_patch16`: the ViT-L/16
  encoder at 224x224 with 16 frames and the 'interpolate' cls token and
  tables, and `CrossAttentionReadout` with 8 heads, 64 Fourier features per
  coordinate (32 octaves), Fourier -> 512 -> 1024, a learnable embedding per
  encoder token, torch's LayerNorm epsilon 1e-5, the MLP without residual,
  queries (t in frames, y, x normalised), sigmoid (x, y) and an occlusion
  logit. Each choice and the key mapping: docs/authors_weights.md.
  """
  config.model.variant = 'large'
  config.model.encoder_positions = 'cls_tables'
  config.model.mask_ratio = 0.0
  r = config.readout
  r.num_heads = 8
  r.fourier_dim = 64
  r.fourier_form = 'octaves'
  r.query_time = 'frames'
  r.query_hidden = 512
  r.token_embed = 'token'
  r.norm_eps = 1e-5
  r.mlp_residual = False
  r.position_head = 'absolute'
  r.num_blocks = 1
  r.query_token = False
  r.frame_tokens = False
