r"""Input-pipeline benchmark: 'video_files' (mp4s) vs 'clip_shards' (JPEGs).

  python -m benchmarks.bench_input                        # 6 mp4s, 64 x 320x240
  python -m benchmarks.bench_input --workers=1,2 --steps=4 --json=input.json
  python -m benchmarks.bench_input --readers=clip_shards --workers=1,2,8 \
      --frames=64,300 --steps=12 --repeats=2   # shards, 64- and 300-frame
  python -m benchmarks.bench_input --gpu_clips_per_s=40   # a measured GPU rate

For each video length in `--frames`, writes `--files` H.264 mp4s (that many
frames at `--width` x `--height`, a textured pattern panning across the
frame plus noise, so that the encoder cannot collapse it) to a temporary
directory and converts them once to clip shards at short side
`--image_size` (`tools.encode_clip_shards`, JPEG quality 90). Then reads
them through `input_pipeline.create_pretrain_iterator` exactly as training
does, with the same seed, so every reader takes the same videos and
starts: dataset 'video_files' (FFmpeg decodes from the file start to the
clip's end, one process per clip) and dataset 'clip_shards' (the clip's
JPEGs only), a pool of `data.num_workers` threads decoding each batch's
clips. Each clip a random 16-frame window (random start), short side at 224
(antialiased), centre-cropped to 224x224, to float32; as host 0 of `--hosts` hosts (each
host decodes only its slice of every global batch).

For each reader and worker count: clips/s (wall), CPU seconds per clip and
clips per CPU-second, i.e. per fully used core. CPU time is that of this
process and its FFmpeg children (getrusage): the figure that holds on a
shared machine. Timed over `--steps` batches after one warm-up batch.
`--repeats` runs every setting that many times, in turn (so that a change
of machine load hits all settings), and reports the median and the range.
Files are in the page cache after the warm-up: disk or network reads are
not measured.

Cores to feed one GPU = the GPU's clips/s x CPU-s per clip. The GPU rate is
`--gpu_clips_per_s`, default ESTIMATED_GPU_CLIPS_PER_S: no GPU step time has
been measured (docs/training.md), so it is estimated from FLOPs.
"""
import json
import os
import resource
import sys
import tempfile
import time

import numpy as np

from benchmarks import cli_args
from configs import pretrain
from vgmae_jax.data import clip_shards
from vgmae_jax.data import input_pipeline
from vgmae_jax.data import transforms
from vgmae_jax.data import video_files
from vgmae_jax.tools import encode_clip_shards

READERS = ('video_files', 'clip_shards')

# The assumed GPU rate (no measurement exists yet; benchmarks/gpu_check.py
# measures it): the base train step is 1.66 TFLOP per clip by XLA's count
# (docs/training.md, Performance; the renderer is not in it), on an H100 SXM
# at 40 % of its 495 TFLOP/s dense TF32 peak (JAX's default float32 matmul
# precision on GPU) = 198 TFLOP/s -> 119 clips/s, 7.5 steps/s at batch 16.
# The renderer and any slower attention only lower this rate, so the
# cores-per-GPU figure it gives is an upper bound.
BASE_TRAIN_FLOPS_PER_CLIP = 1.66e12
H100_TF32_DENSE_FLOPS = 495e12
ASSUMED_MFU = 0.4
ESTIMATED_GPU_CLIPS_PER_S = (H100_TF32_DENSE_FLOPS * ASSUMED_MFU /
                             BASE_TRAIN_FLOPS_PER_CLIP)


def write_videos(directory: str, num_files: int, num_frames: int, height: int,
                 width: int, seed: int = 0) -> list[str]:
  """Writes `num_files` mp4s (uint8 [num_frames, height, width, 3] each).

  Frame t of file k: a smooth random texture of file k shifted by 2 t pixels
  right and t down, plus uniform noise of +-8 levels. Returns the paths.
  """
  import imageio  # pylint: disable=g-import-not-at-top
  rng = np.random.default_rng(seed)
  paths = []
  pad = 2 * num_frames
  for k in range(num_files):
    coarse = rng.random(((height + pad) // 8 + 1, (width + pad) // 8 + 1, 3))
    texture = np.kron(coarse, np.ones((8, 8, 1)))   # 8x8 blocks
    frames = np.empty((num_frames, height, width, 3), np.uint8)
    for t in range(num_frames):
      window = texture[t:t + height, 2 * t:2 * t + width]
      noise = rng.uniform(-8, 8, window.shape)
      frames[t] = np.clip(window * 239 + 8 + noise, 0, 255)
    path = os.path.join(directory, f'video_{k:03d}.mp4')
    imageio.mimwrite(path, frames, fps=25, codec='libx264',
                     macro_block_size=1, quality=7)
    paths.append(path)
  return paths


def _cpu_seconds() -> float:
  """User + system CPU time of this process and its reaped children."""
  own = resource.getrusage(resource.RUSAGE_SELF)
  kids = resource.getrusage(resource.RUSAGE_CHILDREN)
  return own.ru_utime + own.ru_stime + kids.ru_utime + kids.ru_stime


def measure(source: str, *, workers: int, dataset: str = 'video_files',
            num_frames: int = 16, image_size: int = 224, local_batch: int = 8,
            hosts: int = 2, steps: int = 3, seed: int = 0) -> dict:
  """Times the training reader of `dataset` on `source` with `workers`.

  Args:
    source: config.data.video_glob ('video_files') or
      config.data.clip_shards_dir ('clip_shards').
    workers: config.data.num_workers (1 = serial).
    dataset: one of READERS.
    num_frames, image_size: the clip, [num_frames, S, S, 3].
    local_batch: clips per batch of this host (global batch = local_batch *
      hosts).
    hosts: process count; this is host 0.
    steps: batches timed after one warm-up batch.
    seed: data seed.

  Returns:
    A record: reader, clips, wall_s, clips_per_s, cpu_s_per_clip,
    clips_per_cpu_s and the settings.
  """
  config = pretrain.get_config(f'base,dataset={dataset}')
  with config.unlocked():
    if dataset == 'video_files':
      config.data.video_glob = source
    else:
      config.data.clip_shards_dir = source
    config.data.num_workers = workers
    config.model.num_frames = num_frames
    config.model.image_size = image_size
    config.batch_size = local_batch * hosts
  stream = input_pipeline.create_pretrain_iterator(
      config, seed=seed, process_index=0, process_count=hosts, prefetch=0)
  first = next(stream)['video']   # warm-up: page cache, thread start
  assert first.shape == (local_batch, num_frames, image_size, image_size, 3)
  wall0, cpu0 = time.perf_counter(), _cpu_seconds()
  for _ in range(steps):
    batch = next(stream)['video']
  wall, cpu = time.perf_counter() - wall0, _cpu_seconds() - cpu0
  stream.close()
  clips = steps * local_batch
  return {'reader': dataset, 'workers': workers, 'clips': clips,
          'wall_s': wall, 'clips_per_s': clips / wall, 'cpu_s': cpu,
          'cpu_s_per_clip': cpu / clips, 'clips_per_cpu_s': clips / cpu,
          'batch_dtype': str(batch.dtype), 'local_batch': local_batch,
          'hosts': hosts, 'num_frames': num_frames, 'image_size': image_size,
          'load_average_1min': os.getloadavg()[0],
          'cpu_count': os.cpu_count()}


def convert(paths: list[str], out_dir: str, *, short_side: int) -> dict:
  """Converts `paths` to clip shards once; the converter's cost."""
  wall0, cpu0 = time.perf_counter(), _cpu_seconds()
  index = encode_clip_shards.encode_videos(paths, out_dir,
                                           short_side=short_side,
                                           jpeg_quality=90, num_workers=1)
  wall, cpu = time.perf_counter() - wall0, _cpu_seconds() - cpu0
  return {'videos': index['num_videos'], 'frames': index['num_frames'],
          'short_side': short_side, 'jpeg_quality': 90,
          'bytes_per_frame': index['bytes'] / index['num_frames'],
          'wall_s': wall, 'cpu_s_per_video': cpu / len(paths)}


def _stage_timer(out: dict, repeats: int):
  """`timed(name, fn)`: runs fn `repeats` times, stores its CPU-s per run in
  out[name] and returns its last result."""

  def timed(name, fn):
    cpu0 = _cpu_seconds()
    for _ in range(repeats):
      result = fn()
    out[name] = (_cpu_seconds() - cpu0) / repeats
    return result

  return timed


def _resize_and_float_stages(timed, resize_name: str, clip, image_size: int):
  """The stages both readers share after decoding: the short-side resize and
  centre crop (timed as `resize_name`), then to float."""
  clip = timed(resize_name, lambda: (
      transforms.resize_short_side_center_crop(clip, image_size)))
  timed('to float', lambda: transforms.to_float(clip))


def stage_seconds(path: str, *, num_frames: int, image_size: int,
                  repeats: int = 3) -> dict:
  """CPU-s per clip of each stage of `video_files.load_clip` on one file.

  'frame count': the FFmpeg run that counts the frames (a process of its
  own; the reader's `FrameCounts` pays it once per file, not per clip);
  'decode': `read_frames` with the count cached (FFmpeg decode to the end of
  the clip + the pipe); 'resize + crop': the numpy resize of the central
  square (`resize_short_side_center_crop`); 'to float'. Central clips.
  """
  out = {}
  timed = _stage_timer(out, repeats)

  counts = video_files.FrameCounts()
  timed('frame count', lambda: video_files.count_frames(path))
  counts(path)
  clip = timed('decode', lambda: video_files.read_frames(
      path, num_frames, frame_counts=counts))
  _resize_and_float_stages(timed, 'resize + crop', clip, image_size)
  return out


def shard_stage_seconds(shards_dir: str, *, num_frames: int,
                        image_size: int, repeats: int = 3) -> dict:
  """CPU-s per clip of each stage of `clip_shards.load_clip` (record 0).

  'record read': the ArrayRecord read and header parse (all of the video's
  JPEGs are read, only the clip's decoded); 'JPEG decode': the clip's
  frames (PIL); 'crop': `resize_short_side_center_crop` (a crop when the
  stored short side is the image size); 'to float'. Central clips.
  """
  shards = clip_shards.ClipShards(shards_dir)
  out = {}
  timed = _stage_timer(out, repeats)

  record = timed('record read', lambda: shards.record(0))
  clip = timed('JPEG decode', lambda: clip_shards.read_frames(
      record, num_frames, image_size=image_size))
  _resize_and_float_stages(timed, 'crop', clip, image_size)
  shards.close()
  return out


def cores_to_feed(cpu_s_per_clip: float, gpu_clips_per_s: float) -> float:
  """CPU cores that decode `gpu_clips_per_s` clips per second."""
  return cpu_s_per_clip * gpu_clips_per_s


def summarize(records: list[dict]) -> list[dict]:
  """Per (frames, reader, workers), in first-seen order: the median
  clips/s and CPU-s per clip over its repeats, and their (min, max)."""
  groups = {}
  for r in records:
    key = (r['frames'], r['reader'], r['workers'])
    groups.setdefault(key, []).append(r)
  out = []
  for (frames, reader, workers), runs in groups.items():
    row = {'frames': frames, 'reader': reader, 'workers': workers,
           'repeats': len(runs)}
    for name in ('clips_per_s', 'cpu_s_per_clip'):
      values = [r[name] for r in runs]
      row[name] = float(np.median(values))
      row[name + '_range'] = (min(values), max(values))
    row['clips_per_cpu_s'] = 1 / row['cpu_s_per_clip']
    out.append(row)
  return out


def run(*, files: int = 6, frames=(64,), width: int = 320,
        height: int = 240, workers=(1, 2), steps: int = 3,
        local_batch: int = 8, hosts: int = 2, num_frames: int = 16,
        image_size: int = 224, readers=READERS, repeats: int = 1,
        gpu_clips_per_s: float = ESTIMATED_GPU_CLIPS_PER_S) -> dict:
  """For each video length in `frames`: writes the videos and their shards,
  measures each reader and worker count on the same positions,
  `repeats` times in turn; returns the results ('records': every run, with
  'frames' and 'repeat'; 'summary': per setting, the median and range over
  the repeats)."""
  records, conversion, stages, shard_stages = [], {}, {}, {}
  write_s = 0.0
  for length in frames:
    with tempfile.TemporaryDirectory() as directory:
      t0 = time.perf_counter()
      paths = write_videos(directory, files, length, height, width)
      write_s += time.perf_counter() - t0
      shards_dir = os.path.join(directory, 'shards')
      conversion[str(length)] = convert(paths, shards_dir,
                                        short_side=image_size)
      sources = {'video_files': os.path.join(directory, '*.mp4'),
                 'clip_shards': shards_dir}
      for repeat in range(repeats):  # interleaved: load changes hit all
        for reader, w in ((r, w) for r in readers for w in workers):
          record = measure(sources[reader], workers=w, dataset=reader,
                           num_frames=num_frames,
                           image_size=image_size, local_batch=local_batch,
                           hosts=hosts, steps=steps)
          records.append({'frames': length, 'repeat': repeat, **record})
      if 'video_files' in readers:
        stages[str(length)] = stage_seconds(
            paths[0], num_frames=num_frames, image_size=image_size)
      if 'clip_shards' in readers:
        shard_stages[str(length)] = shard_stage_seconds(
            shards_dir, num_frames=num_frames, image_size=image_size)
  for r in records:
    r['cores_per_gpu'] = cores_to_feed(r['cpu_s_per_clip'], gpu_clips_per_s)
  summary = summarize(records)
  for r in summary:
    r['cores_per_gpu'] = cores_to_feed(r['cpu_s_per_clip'], gpu_clips_per_s)
  return {'videos': {'files': files, 'frames': list(frames), 'width': width,
                     'height': height, 'write_s': write_s},
          'conversion': conversion,
          'gpu_clips_per_s': gpu_clips_per_s,
          'gpu_rate_source': ('--gpu_clips_per_s' if gpu_clips_per_s !=
                              ESTIMATED_GPU_CLIPS_PER_S else
                              'estimate: 1.66 TFLOP/clip at 40 % of an H100 '
                              "TF32 peak (bench_input's module doc)"),
          'stage_cpu_s_per_clip': stages,
          'shard_stage_cpu_s_per_clip': shard_stages, 'records': records,
          'summary': summary}


def format_report(result: dict) -> str:
  """The table, the stage lines and the cores-per-GPU lines."""
  v, rate = result['videos'], result['gpu_clips_per_s']
  r0 = result['records'][0]
  lines = [f"{v['files']} mp4s of {'/'.join(map(str, v['frames']))} frames "
           f"at {v['width']}x{v['height']} -> clips {r0['num_frames']}x"
           f"{r0['image_size']}x{r0['image_size']}, host 0 of "
           f"{r0['hosts']}, {r0['local_batch']} clips per batch; "
           f"{r0['cpu_count']} cores, 1-min load "
           f"{max(r['load_average_1min'] for r in result['records']):.1f} "
           '(highest)']
  for length, c in result['conversion'].items():
    lines.append(f'Conversion to clip shards (once), {length}-frame videos: '
                 f"short side {c['short_side']}, JPEG quality "
                 f"{c['jpeg_quality']}, {c['bytes_per_frame'] / 1024:.1f} KiB "
                 f"per frame, {c['cpu_s_per_video']:.2f} CPU-s per video")
  repeats = result['summary'][0]['repeats']
  spread = ' (median, min-max of ' + str(repeats) + ' runs)' if (
      repeats > 1) else ''
  lines += [f'| videos | reader | workers | clips/s (wall){spread} '
            f'| CPU-s per clip{spread} | clips per CPU-s (one core) | '
            f'cores for {rate:.0f} clips/s |',
            '|---|---|---|---|---|---|---|']

  def cell(row, name, digits):
    low, high = row[name + '_range']
    text = f'{row[name]:.{digits}f}'
    return text + (f' ({low:.{digits}f}-{high:.{digits}f})'
                   if repeats > 1 else '')

  for r in result['summary']:
    lines.append(f"| {r['frames']} frames | {r['reader']} | "
                 f"{r['workers']} | {cell(r, 'clips_per_s', 2)} | "
                 f"{cell(r, 'cpu_s_per_clip', 3)} | "
                 f"{r['clips_per_cpu_s']:.2f} | {r['cores_per_gpu']:.1f} |")
  for name, key in (('video_files', 'stage_cpu_s_per_clip'),
                    ('clip_shards', 'shard_stage_cpu_s_per_clip')):
    for length, times in result[key].items():
      stages = ', '.join(f'{k} {x:.4f}' for k, x in times.items())
      lines.append(f'{name} CPU-s per clip by stage ({length}-frame videos, '
                   f'serial, central clip): {stages}')
  for reader in READERS:
    worst = [r['cores_per_gpu'] for r in result['summary']
             if r['reader'] == reader]
    if worst:
      lines.append(f"GPU rate {rate:.1f} clips/s "
                   f"({result['gpu_rate_source']}) needs up to "
                   f'{max(worst):.1f} cores of decoding per GPU with '
                   f'{reader}.')
  return '\n'.join(lines)


def main(argv=None) -> dict:
  parser = cli_args.Parser(prog='python -m benchmarks.bench_input',
                           description=__doc__.split('\n')[0])
  parser.add_argument('--files', type=cli_args.positive_int, default=6)
  parser.add_argument('--frames', type=cli_args.int_list(1), default=[64],
                      help='video lengths to measure (frames per video)')
  parser.add_argument('--width', type=cli_args.positive_int, default=320)
  parser.add_argument('--height', type=cli_args.positive_int, default=240)
  parser.add_argument('--workers', type=cli_args.int_list(1), default=[1, 2],
                      help='decode threads to compare (data.num_workers)')
  parser.add_argument('--readers', type=cli_args.choice_list(READERS),
                      default=list(READERS))
  parser.add_argument('--steps', type=cli_args.positive_int, default=3)
  parser.add_argument('--repeats', type=cli_args.positive_int, default=1,
                      help='runs of every setting, in turn (median shown)')
  parser.add_argument('--local_batch', type=cli_args.positive_int, default=8)
  parser.add_argument('--hosts', type=cli_args.positive_int, default=2)
  parser.add_argument('--num_frames', type=cli_args.positive_int, default=16)
  parser.add_argument('--image_size', type=cli_args.positive_int, default=224)
  parser.add_argument('--gpu_clips_per_s', type=cli_args.positive_float,
                      default=ESTIMATED_GPU_CLIPS_PER_S)
  parser.add_argument('--json', default='')
  args = parser.parse_args(sys.argv[1:] if argv is None else argv)
  if min(args.frames) < args.num_frames:
    parser.error(f'argument --frames: {min(args.frames)} frames are fewer '
                 f'than the clip (--num_frames={args.num_frames})')
  if args.json and not os.path.isdir(os.path.dirname(args.json) or '.'):
    parser.error(f'argument --json: no such directory: '
                 f'{os.path.dirname(args.json)!r}')
  result = run(files=args.files, frames=args.frames, width=args.width,
               height=args.height, workers=args.workers, steps=args.steps,
               local_batch=args.local_batch, hosts=args.hosts,
               num_frames=args.num_frames, image_size=args.image_size,
               readers=args.readers,
               repeats=args.repeats, gpu_clips_per_s=args.gpu_clips_per_s)
  print(format_report(result))
  if args.json:
    with open(args.json, 'w') as f:
      json.dump(result, f, indent=1)
  return result


if __name__ == '__main__':
  main()
