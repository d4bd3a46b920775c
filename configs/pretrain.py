r"""Video-GMAE self-supervised pretraining.

Config argument (big_vision style): a variant or a recipe, then options.

Variants:
  tiny   CPU-sized model on the built-in synthetic dataset (the README demo).
         python -m vgmae_jax.main --config=configs/pretrain.py:tiny --workdir=/tmp/tiny
  base   ViT-B/16 encoder, 512x8 decoder, 16 frames at 224x224, 256 Gaussians
         (paper: 64 V100s, batch 128, 90 epochs).
         python -m vgmae_jax.main --config=configs/pretrain.py:base,dataset=video_files \
             --config.data.video_glob='/data/kinetics/train/*.mp4' --workdir=gs://...
         dataset=clip_shards with --config.data.clip_shards_dir=DIR reads the same
         videos pre-decoded to JPEG shards (docs/input_pipeline.md), ~6x less CPU.
  large  ViT-L/16 encoder, same decoder.
  authors_base
         the architecture of the authors' released zero-shot checkpoint
         (`mae_vit_base_patch16`, 224x224, 16 frames, 256 Gaussians, mask
         ratio 0, their code paths; docs/authors_weights.md). Convert their
         file with `python -m vgmae_jax.tools.convert_authors`.

Recipes (`RECIPES`): the variant, scene and changes that rebuild a shipped
checkpoint, `pretrained/<name>.npz` (docs/checkpoints.md):
  tiny_2frame       tiny with 2-frame windows, 25k steps (synthetic scenes).
  tiny_photos_flow  tiny_2frame fine-tuned on real-photo videos with the
                    warping loss.
  tiny_photos_flow_128  tiny_photos_flow continued 3000 steps at 128 x 128
                    with 256 Gaussians, 4 per query.
  tiny_photos_flow_128_6k  the same as one 6000-step run.
  tiny_photos_flow_128_12k  tiny_photos_flow_128_6k continued 6000 steps.
  tiny_photos_flow_128_18k  tiny_photos_flow_128_12k continued 6000 steps
                    on harder videos (_HARDER_VIDEOS).
  tiny_photos_flow_128_24k  tiny_photos_flow_128_18k continued 6000 steps
                    on the same videos (the shipped default checkpoint).
         python -m vgmae_jax.main --config=configs/pretrain.py:tiny_photos_flow \
             --workdir=runs/tiny_photos_flow

Options:
  dataset=synthetic | photos | video_files | clip_shards | kubric
  model_name=vgmae | pixel_mae (the paper's Table 1 baseline, same encoder)
  scene=photos  (with a variant) the real-photo fine-tuning recipe:
         data.dataset='photos' (data.photo_*; tiny: 768 train videos,
         continuing pretrained/tiny_2frame.npz;
         docs/log/2026-12-24_real_photos.md).
         Video family: --config.data.photo_family=rigid (default, the
         recipe's videos) | fast | occluders | lighting | nonrigid |
         blur_noise | hard; photos: --config.data.photo_pool=all (every
         photograph the packages ship), per-video photo scale
         --config.data.photo_min_view / photo_max_view.
  camera=none | pose  a per-frame camera the decoder predicts
         (model.camera_motion; docs/camera.md); default: the variant's own
         (the paper's static camera).
  gaussians=N  the Gaussian budget per frame (model.num_gaussians; default:
         the variant's own, 256 at paper scale; docs/renderer.md for what a
         larger budget costs). E.g. `:base,camera=pose,gaussians=1024`.
  per_query=K  Gaussians decoded per query token (model.gaussians_per_query;
         default 1, the paper), e.g. `:tiny,gaussians=1024,per_query=4`: the
         decoder of n = 256 with the renderer of n = 1024.
  runlocal  a few steps of a small batch (smoke tests).

Any field can be overridden: `--config.total_steps=200 --config.model.mask_ratio=0.9`.
`defaults()` holds every field's one default (the paper's behaviour); a
variant, scene or recipe lists only what it changes. Derived quantities (mask
counts, per-device batch) are computed in code, never here. Training length
is `config.total_steps`; nothing converts epochs to steps (the paper's 90
epochs of Kinetics-400, ~240k clips, at batch 128 are ~170k steps).
"""
import ml_collections

from vgmae_jax import config_files
from vgmae_jax.models import camera_motion
from vgmae_jax.models import decoder_priors
from vgmae_jax.tracking import zero_shot

common = config_files.sibling(__file__, 'common')

VARIANTS = ('tiny', 'base', 'large', 'authors_base')
SCENES = ('shapes', 'photos')

# The 128 x 128 continuation of tiny_photos_flow (n = 256 Gaussians, 4 per
# query), shared by the recipes that start or continue it.
_PHOTOS_128 = {
    'model.flow_loss_weight': 0.5,
    'model.image_size': 128,
    'data.photo_resolution': 128,
    'model.num_gaussians': 256,
    'model.gaussians_per_query': 4,
    'init_from': common.PHOTOS_64_CHECKPOINT,
    'init_grow_budget': True,
    'init_delta_scale': 1.0,
    'warmup_steps': 100,
    'checkpoint_every': 500,
    'eval_every': 0,
    'track_eval.enabled': False,
}

# Harder training videos than the 'rigid' family's (photo_sets.FAMILIES):
# up to 6 sprites that may enter or leave, mild deformation and lighting
# change (half the 'nonrigid' / 'lighting' families' strength), and speeds
# up to past the 'fast' family's (camera 9 px, sprites 11.5 px per frame at
# 256 x 256); each a per-video maximum, so slow and easy videos stay in.
_HARDER_VIDEOS = {
    'data.photo_num_sprites': (1, 6),
    'data.photo_enter_leave': 0.5,
    'data.photo_nonrigid': 0.06,
    'data.photo_lighting': 0.2,
    'data.photo_local_light': 0.15,
    'data.photo_max_pan': 0.035,
    'data.photo_max_sprite_speed': 0.045,
}

# Shipped checkpoints: `configs/pretrain.py:<name>` rebuilds
# `pretrained/<name>.npz` with no further flag (tests/test_configs.py checks
# each `pretrained/<name>.json` against it). A new one is one entry here.
RECIPES = {
    # What made tracking emerge on 2 CPU cores (docs/checkpoints.md):
    # 2-frame windows trained 25k steps, frame stride 3, no colour deltas.
    'tiny_2frame': common.Recipe('tiny', changes={
        'model.num_frames': 2,
        'model.delta_color': False,
        'model.priors.color_init': 'visible',
        'data.frame_stride': 3,
        'data.synthetic_num_train': 1024,
        'total_steps': 25_000,
        'warmup_steps': 300,
        'log_every': 250,
        'checkpoint_every': 1000,
        'eval_every': 2500,
        'track_eval.num_videos': 8,
        'track_eval.pretrained_checkpoint': '',
        'track_eval.showcase_checkpoint': '',
    }),
    # tiny_2frame fine-tuned on real-photo videos (scene=photos) with the
    # warping loss on the rendered flow (docs/motion_fit.md).
    'tiny_photos_flow': common.Recipe('tiny', scene='photos', changes={
        'model.flow_loss_weight': 0.5,
    }),
    # tiny_photos_flow continued at 128 x 128 with 4 Gaussians per query
    # (the same 64 queries per frame, n = 256; the sin-cos position tables
    # take the 4x larger patch grid with the same params;
    # docs/log/2026-12-24_real_footage_levers.md).
    'tiny_photos_flow_128': common.Recipe(
        'tiny', scene='photos', changes=_PHOTOS_128),
    # The same as one 6000-step run (the cosine schedule over 6000 steps;
    # docs/checkpoints.md).
    'tiny_photos_flow_128_6k': common.Recipe(
        'tiny', scene='photos', changes={**_PHOTOS_128, 'total_steps': 6000}),
    # tiny_photos_flow_128_6k continued 6000 steps (a new cosine schedule;
    # its heads already hold 4 Gaussians per query).
    'tiny_photos_flow_128_12k': common.Recipe(
        'tiny', scene='photos', changes={
            **_PHOTOS_128, 'init_from': common.PHOTOS_128_6K_CHECKPOINT,
            'init_grow_budget': False, 'total_steps': 6000}),
    # tiny_photos_flow_128_12k continued 6000 steps on _HARDER_VIDEOS (a
    # new schedule; docs/log/2026-12-24_harder_training_videos.md).
    'tiny_photos_flow_128_18k': common.Recipe(
        'tiny', scene='photos', changes={
            **_PHOTOS_128, **_HARDER_VIDEOS,
            'init_from': common.PHOTOS_128_12K_CHECKPOINT,
            'init_grow_budget': False, 'total_steps': 6000}),
    # tiny_photos_flow_128_18k continued 6000 steps on the same videos (a
    # new schedule; docs/log/2026-12-24_selection_photos.md).
    'tiny_photos_flow_128_24k': common.Recipe(
        'tiny', scene='photos', changes={
            **_PHOTOS_128, **_HARDER_VIDEOS,
            'init_from': common.PHOTOS_128_18K_CHECKPOINT,
            'init_grow_budget': False, 'total_steps': 6000}),
}


def get_config(arg=None):
  """Returns the locked pretraining config for `arg` (see module docstring)."""
  arg = common.parse_arg(arg, variant='tiny', dataset='synthetic',
                         runlocal=False, model_name='vgmae', scene='shapes',
                         camera='none', gaussians=0, per_query=1)
  recipe = common.recipe_for(arg, RECIPES)
  if arg.variant not in VARIANTS:
    raise ValueError(f'config variant must be one of {VARIANTS} or a recipe '
                     f'{sorted(RECIPES)}, got {arg.variant!r}')
  if arg.scene not in SCENES:
    raise ValueError(f'config argument scene: expected one of {SCENES}, '
                     f'got {arg.scene!r}')
  config = defaults()
  config.variant = config.model.variant = arg.variant
  config.model_name = arg.model_name
  config.data.dataset = arg.dataset
  if arg.variant == 'tiny':
    _tiny(config)
  else:
    _paper_scale(config)
  if arg.variant == 'authors_base':
    _authors_base(config)
  if arg.scene == 'photos':
    _photos(config)
  if recipe is not None:
    common.apply_changes(config, recipe.changes)
  if arg.camera not in camera_motion.CAMERA_MOTIONS:
    raise ValueError(f'config argument camera: expected one of '
                     f'{camera_motion.CAMERA_MOTIONS}, got {arg.camera!r}')
  if arg.camera != 'none':
    config.model.camera_motion = arg.camera
  if arg.gaussians < 0:
    raise ValueError(f'config argument gaussians: expected n >= 1 (or 0: the '
                     f"variant's own), got {arg.gaussians}")
  if arg.gaussians:
    config.model.num_gaussians = arg.gaussians
  if arg.per_query != 1:
    config.model.gaussians_per_query = arg.per_query
  decoder_priors.num_queries(config.model)   # a divisor of n, or one line
  if arg.runlocal:
    config.batch_size = 4
    config.total_steps = 10
    config.log_every = 2
  config.lock()
  return config


def defaults() -> ml_collections.ConfigDict:
  """Every field with its one default: the paper's model and schedule.

  Where the paper's text and the authors' released code differ, a switch
  selects either; its comment says which value follows which source (the
  authors' code: docs/authors_weights.md). Stored checkpoint configs that
  predate a field are read with this value
  (`vgmae_jax.evals.loading.read_stored_config`).
  """
  config = ml_collections.ConfigDict()
  config.variant = 'base'
  config.seed = 0
  # 'vgmae' (Gaussian decoder) or 'pixel_mae' (MAE-ST style patch decoder,
  # the paper's Table 1 baseline, same encoder).
  config.model_name = 'vgmae'
  config.model = _model()
  config.data = _data()

  # Optimiser (the paper: AdamW 1e-3, wd 5e-2, 2000 warm-up steps, cosine
  # decay to 0, clip 2.0, batch 128; betas as MAE-ST).
  config.batch_size = 128              # global
  config.total_steps = 100_000
  config.warmup_steps = 2000
  config.lr = 1e-3
  config.weight_decay = 5e-2           # not applied to biases and norm scales
  config.b1 = 0.9
  config.b2 = 0.95
  config.grad_clip = 2.0
  config.delta_lr_mult = 1.0           # delta head's lr multiplier (no weight decay when != 1)
  config.grad_accum_steps = 1          # micro-batches per update (vgmae_jax/train/grad_accum.py)
  config.on_nonfinite = 'stop'         # 'stop' | 'skip' a non-finite update (finite_guard)
  config.max_nonfinite_skips = 10      # 'skip': consecutive skips before stopping

  # Logging and checkpoints.
  config.log_every = 50
  config.checkpoint_every = 1000
  config.keep_checkpoints = 3
  # Multi-process runs: a process whose peer has sent no heartbeat for this
  # long (or whose coordinator stops answering) exits with one line and code
  # 75 (train.interruptions.PeerWatch); JAX's own heartbeat timeout is set
  # to twice it (jax.distributed.initialize(heartbeat_timeout_seconds=)).
  config.peer_timeout_s = 60
  config.init_from = ''                # checkpoint dir to initialise params from
  # Set by tools.convert_authors: the authors' file and which of its weights
  # (EMA or live) this model holds ('' = trained here).
  config.source_weights = ''
  # Multiplies the delta head's kernel after init_from: when the delta bound
  # changes from b0 to b1, b0 / b1 keeps the small-motion response
  # (b * tanh(r) ~ b * r) while the larger bound stops saturating.
  config.init_delta_scale = 1.0
  # init_from a model with a shorter window (e.g. 2 frames into 4): its
  # per-frame params (time embeddings, per-frame queries) grow by repeating
  # the last frame's rows (train_state.grow_window). Needs a release .npz.
  config.init_grow_window = False
  # init_from a model of one Gaussian per query into one of
  # model.gaussians_per_query = k (same queries, k times the Gaussians): the
  # heads' columns are tiled k times (train_state.grow_budget). Needs a
  # release .npz.
  config.init_grow_budget = False
  config.eval_every = 0                # 0 = only at the end
  config.eval_num_clips = 16           # held-out clips for PSNR vs mean-colour floor
  config.track_eval = _track_eval()
  return config


def _model() -> ml_collections.ConfigDict:
  """`config.model`: the paper's Video-GMAE (section 3, "Model")."""
  model = ml_collections.ConfigDict()
  model.variant = 'base'               # size table: vgmae_jax.models.vit
  model.image_size = 224               # square input frames
  model.patch_size = 16                # frame-level 2-D patches
  model.num_frames = 16                # k
  model.num_gaussians = 256            # n (per frame)
  # k Gaussians decoded per query token, q = n / k queries per frame (not in
  # the paper: 1 = its one query per Gaussian). The decoder's cost follows q,
  # the renderer's grows well below n (docs/renderer.md): a larger budget n
  # at k > 1 costs about what n / k costs (models/vgmae.py).
  model.gaussians_per_query = 1
  model.mask_ratio = 0.95              # over all T x L tokens
  # 'learnable': the paper's text; 'sincos': the authors' code (fixed).
  model.time_embedding = 'learnable'
  # 'sincos': fixed 2-D sin-cos + time_embedding, no cls token (the paper's
  # text); 'cls_tables': the authors' release (their training type
  # 'interpolate'): stored spatial table with a cls row + temporal table and
  # a cls token (models/position_tables.py).
  model.encoder_positions = 'sincos'
  # False: full decoder attention (the paper's text); True: token-level
  # causal attention over [visible ; queries] (the authors' CausalBlock,
  # sdpa is_causal=True; models/attention.CausalMask).
  model.causal_decoder = False
  # -1: visible tokens in raster order (deterministic); >= 0: a fixed
  # permutation drawn from this seed (the authors shuffle at every call;
  # models/mae.py).
  model.token_shuffle_seed = -1
  # 'normalize': raw + (1,0,0,0) normalised (ours; the paper does not say);
  # 'shoemake': the authors' sigmoid + Shoemake's uniform mapping
  # (models/gaussians.py).
  model.rotation_head = 'normalize'
  model.delta_mean = True              # the paper's Table 3 ablation switches
  model.delta_color = True
  # Colour of frame t >= 1: 'authors': sigmoid(logit_0 + d_t) (the authors'
  # code); 'paper': cumulative, G_t = dG_t + G_{t-1} (the paper's text);
  # 'absolute': sigmoid(d_t) (the authors' released checkpoint).
  model.color_delta_form = 'authors'
  model.mean_bound = 5.0               # mean = mean_bound * tanh (x, y)
  model.mean_bound_z = 5.0             # same for z (depth = camera_tz + z)
  model.delta_mean_bound = 0.5         # delta = delta_mean_bound * tanh
  model.scale_max = 1.0                # scale = scale_max * sigmoid, world units
  model.opacity_bias = 0.0             # initial opacity logit offset
  # The authors' camera: horizontal FOV, fx = fy = W / 2 / tan(fov / 2), at
  # this world-to-camera z translation (render/camera.py).
  model.camera_fov_deg = 90.0
  model.camera_tz = 8.0
  model.priors = _priors()
  model.render_tile_size = 16          # renderer tiling (performance only)
  model.dropout = 0.0
  model.attention = 'auto'             # 'xla' | 'cudnn' | 'blockwise' | 'auto' (models/attention.py)
  model.remat = 'none'                 # per block: 'none' | 'full' | 'save_dots' (docs/training.md)
  model.scan_layers = 'none'           # 'none' | 'decoder' | 'all' (models/layer_scan.py)
  model.dtype = 'float32'              # compute dtype; params/optimiser/renderer/loss stay float32
  # pixel_mae only: False = raw pixel targets; True = MAE's per-patch
  # normalised targets (MAE / MAE-ST's norm_pix_loss).
  model.norm_pix_loss = False
  model.loss_pyramid_levels = 1        # >1: coarse-to-fine MSE (losses.pyramid_mse)
  # Not in the paper: the warping loss on the rendered flow
  # (train/flow_loss.py, docs/motion_fit.md), off at 0.
  model.flow_loss_weight = 0.0
  model.flow_photometric = 'charbonnier'  # its error: 'charbonnier' | 'census' (UFlow's, lighting-robust)
  model.flow_occlusion_mask = False     # leave out forward-backward-inconsistent pixels (UnFlow)
  # The flow of the tracker and of the warping loss: the paper's
  # sum_i w_i d_i (False) or that divided by alpha = sum_i w_i (True), so
  # partial coverage does not shorten the motion (tracking/zero_shot.py).
  model.flow_normalize = False
  # Not in the paper (its Limitations: the static camera): 'pose' = the
  # decoder predicts each frame's camera relative to frame 0, zero-initialised
  # to the paper's static camera (models/camera_motion.py).
  model.camera_motion = 'none'          # 'none' (the paper) | 'pose'
  model.gaussian_motion_weight = 0.0    # >0: L1 prior on the Gaussians' delta-means (camera takes global motion)
  return model


def _priors() -> ml_collections.ConfigDict:
  """`config.model.priors`: decoder priors for small budgets, all off.

  Not in the paper; `tiny` switches them on (docs/training.md, "Decoder
  priors"; models/decoder_priors.py).
  """
  priors = ml_collections.ConfigDict()
  priors.mean_init = 'none'            # 'none' | 'grid' (start tiling the view)
  priors.zero_init_delta = False       # zero-init the delta head (static at init)
  priors.head_init_scale = 1.0         # variance scale of the frame-0 head init
  priors.decoder_pos_embed = False     # fixed sin-cos (x, y, t) on decoder tokens
  priors.decoder_locality = 0.0        # >0: local query->patch attention bias (patches)
  priors.query_from_patches = False    # add the visible patch token under each query
  priors.color_init = 'none'           # 'visible'/'visible_all': colours start at nearby visible pixels
  priors.color_init_sigma = 1.0        # its kernel width (patches, frames)
  return priors


def _data() -> ml_collections.ConfigDict:
  """`config.data`: the pretraining videos."""
  data = ml_collections.ConfigDict()
  data.dataset = 'synthetic'           # 'synthetic' | 'photos' | 'video_files' | 'clip_shards' | 'kubric'
  data.data_dir = ''                   # tfds data_dir ('' = <workdir>/tfds for synthetic)
  data.video_glob = ''                 # for 'video_files': glob or comma-separated list
  data.synthetic_resolution = 256      # synthetic videos are generated at this size
  data.synthetic_num_frames = 24       # frames per synthetic video
  data.synthetic_num_train = 2000
  data.synthetic_num_eval = 64
  data.synthetic_camera_pan = False
  data.synthetic_texture_scale = 1.0   # texture frequency multiplier (synthetic.generate_video)
  data.shuffle_buffer = 256            # 'kubric' (tf.data)
  data.frame_stride = 1                # clip = every frame_stride-th frame
  data.eval_video_glob = ''            # 'video_files' held-out clips ('' = video_glob)
  data.clip_shards_dir = ''            # for 'clip_shards': tools.encode_clip_shards output (docs/input_pipeline.md)
  data.eval_clip_shards_dir = ''       # 'clip_shards' held-out clips ('' = clip_shards_dir)
  data.num_workers = 0                 # 'video_files'/'clip_shards' decode threads (0 = min(16, cores); 1 = serial)
  common.add_photo_fields(data)        # 'photos': data.photo_* (photo_sets)
  return data


def _track_eval() -> ml_collections.ConfigDict:
  """`config.track_eval`: the zero-shot tracking eval after training."""
  track = ml_collections.ConfigDict()
  track.enabled = True
  track.num_videos = 8
  track.query_mode = 'strided'
  track.trackers = 'zero_shot,zero_motion'  # comma list (+ lucas_kanade)
  track.top_k = zero_shot.TOP_K       # the paper's tracker settings
  track.tau_vis = zero_shot.TAU_VIS
  track.beta = zero_shot.BETA
  # A checkpoint (workdir, checkpoint dir or .npz + .json) scored beside the
  # model just trained, as the column 'zero_shot_pretrained'; relative paths
  # also resolve from the repository root ('' = none).
  track.pretrained_checkpoint = ''
  # A checkpoint tracked on held-out videos of ITS OWN training data (with
  # its own beta) after training, for the pictures ('' = none; the demo:
  # the shipped checkpoint on photo validation videos).
  track.showcase_checkpoint = ''
  track.showcase_videos = 2
  return track


def _paper_scale(config: ml_collections.ConfigDict) -> None:
  """`base`, `large`, `authors_base`: the paper's sizes on its hardware.

  Blocks recomputed in the backward and the decoder run as one scan, so one
  layer's activations are live at a time (temporaries per clip: base 1.04 GB
  instead of 31.3, large 1.90; docs/training.md, "Memory"). Same values as
  'none'.
  """
  config.model.remat = 'full'
  config.model.scan_layers = 'decoder'


def _tiny(config: ml_collections.ConfigDict) -> None:
  """`tiny`: the CPU-sized demo (64x64, 8 frames, 64 Gaussians).

  Each choice measured (docs/log/): mask ratio 0.5 (+3.3 dB at 300 steps
  where 0.75 gives +2.5 dB); 64 Gaussians on a grid (full coverage at step
  0, so the tracker starts at the zero-motion floor), opaque (sigmoid(2) =
  0.88), depth kept near 8 (mean_bound_z = 1) so projected motion cannot
  blow up, x/y bound 10 so the image border is reachable, static Gaussians
  at init (zero_init_delta), and a camera pan in the data so the
  zero-motion baseline is not trivially perfect on the static background.
  Colour deltas on (as the paper): without them later frames fall behind
  frame 0. Textures 0.35x as fine as the default scenes (at 64x64 the
  default textures are mostly detail finer than the 8-px Gaussian spacing:
  even the exact 8x8-block mean image is only +1.4 dB over the mean-colour
  floor; at 0.35x it is +3.7 dB). Decoder priors that make every query read
  its own grid cell: local attention bias (sigma 1 patch), the visible patch
  token added to its query, and every frame's colours starting at the nearby
  visible pixels (sigma 0.5 patch), with a head that starts at ~0
  (head_init_scale 1e-6) so the step-0 render is that data-initialised one
  (+1.9 dB unmasked) instead of a perturbed one (-3.4 dB at 0.05).
  """
  m, p, d, track = (config.model, config.model.priors, config.data,
                    config.track_eval)
  m.image_size = 64
  m.patch_size = 8
  m.num_frames = 8
  m.num_gaussians = 64
  m.mask_ratio = 0.5
  m.mean_bound = 10.0
  m.mean_bound_z = 1.0
  m.scale_max = 2.5
  m.opacity_bias = 2.0
  p.mean_init = 'grid'
  p.zero_init_delta = True
  p.head_init_scale = 1e-6
  p.decoder_pos_embed = True
  p.decoder_locality = 1.0
  p.query_from_patches = True
  p.color_init = 'visible_all'
  p.color_init_sigma = 0.5
  d.synthetic_resolution = 64
  d.synthetic_num_train = 256
  d.synthetic_num_eval = 16
  d.synthetic_camera_pan = True
  d.synthetic_texture_scale = 0.35
  config.batch_size = 8
  config.total_steps = 300
  config.warmup_steps = 30
  config.log_every = 25
  config.checkpoint_every = 200
  track.num_videos = 16
  # The longer run on these scenes (RECIPES['tiny_2frame']); its zero-shot
  # column sits beside this run's.
  track.pretrained_checkpoint = common.SYNTHETIC_CHECKPOINT
  track.showcase_checkpoint = common.SHIPPED_CHECKPOINT


def _authors_base(config: ml_collections.ConfigDict) -> None:
  """`authors_base`: the model of the authors' `zeroshot_checkpoint.ckpt`.

  What their zero-shot script builds (scripts/launch_zeroshot_davis_eval.sh
  with configs/gmae_ema.yaml): `mae_vit_base_patch16` (ViT-B/16 encoder,
  512-wide 8-block decoder with 16 heads, LayerNorm eps 1e-6, qkv biases)
  at 224x224 with 16 frames and 256 Gaussians per frame, nothing masked;
  'interpolate' in the training type (cls token + stored tables, no decoder
  position embedding); random_frames off, so the decoder blocks are causal;
  one shared 14-channel linear on every query (no linear_deltas,
  scale_vocab 1) whose frame t >= 1 mean channels are 0.5 tanh deltas
  (mean_deltas on) and colour channels the frame's own logits (rgb_deltas
  off); scales 1.0 * sigmoid, Shoemake rotations, opacity sigmoid; camera
  90-degree FOV at z = 8, white background. Everything else is the
  defaults. Each choice and the key mapping: docs/authors_weights.md.
  """
  m = config.model
  m.variant = 'base'
  m.mask_ratio = 0.0
  m.encoder_positions = 'cls_tables'
  m.causal_decoder = True
  m.rotation_head = 'shoemake'
  m.color_delta_form = 'absolute'


def _photos(config: ml_collections.ConfigDict) -> None:
  """`scene=photos`: pretraining on the real-photo videos (data.photo_sets).

  For `tiny`, the photo fine-tune measured in docs/log/ (alone a negative
  result; with the warping loss it is RECIPES['tiny_photos_flow']): continue
  the synthetic checkpoint (`pretrained/tiny_2frame.npz`, same architecture:
  2-frame windows, no colour deltas, 64 Gaussians) on real-photo clips at
  frame stride 1 (the evaluator's adjacent frames), with a 4x larger delta
  bound (the synthetic bound saturates at 2 px per frame at 64x64; the head
  kernel is scaled by 1/4 so small motions keep their response), a 3-level
  coarse-to-fine loss, the delta head at 3x the learning rate, and a
  fine-tuning schedule. Other variants only switch the data (photos of the
  sizes of the variant's synthetic set).
  """
  d = config.data
  d.dataset = 'photos'
  d.photo_resolution = d.synthetic_resolution
  d.photo_num_frames = d.synthetic_num_frames
  d.photo_num_train = d.synthetic_num_train
  d.photo_num_eval = d.synthetic_num_eval
  if config.variant != 'tiny':
    return
  m = config.model
  m.num_frames = 2
  m.delta_color = False
  m.priors.color_init = 'visible'
  m.delta_mean_bound = 2.0
  m.loss_pyramid_levels = 3
  config.init_from = common.SYNTHETIC_CHECKPOINT
  config.init_delta_scale = 0.25
  config.delta_lr_mult = 3.0
  d.frame_stride = 1
  d.photo_num_train = 768
  d.photo_num_eval = 16
  config.lr = 3e-4
  config.warmup_steps = 200
  config.total_steps = 3000
  config.log_every = 250
  config.checkpoint_every = 1000
  config.eval_every = 1000
  config.track_eval.num_videos = 16
  config.track_eval.pretrained_checkpoint = ''
  config.track_eval.showcase_checkpoint = ''  # the hook scores photos already
