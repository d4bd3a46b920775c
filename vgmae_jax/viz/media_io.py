"""Image conversion, video / image files and notebook display.

`to_uint8` / `to_float01` / `check_video` convert and check images [H, W, 3]
(or [H, W], [H, W, 4]) and videos [T, H, W, 3], uint8 in [0, 255] or float
in [0, 1] (JAX arrays are accepted). Files:
  * `.mp4`: H.264 (yuv420p) through the ffmpeg binary bundled with
    `imageio-ffmpeg`, so no system ffmpeg is needed. yuv420p needs even frame
    sizes, so odd heights/widths are padded by one replicated edge pixel.
  * `.gif`: same ffmpeg, one palette per clip, looping forever.
  * `.png`: Pillow.
`show_video` / `show_images` display in a notebook (mediapy).
"""
import os
import pathlib
import shutil
from typing import Any, Sequence

import numpy as np

ArrayLike = Any
PathLike = str | os.PathLike


def to_uint8(images: ArrayLike, *, name: str = 'images') -> np.ndarray:
  """Converts uint8 or float-in-[0, 1] images/videos to uint8.

  Args:
    images: any shape; uint8 (returned as is), bool (0/255) or float in
      [0, 1] (clipped, then rounded). Float data that clearly lies in
      [-1, 1] (minimum below -0.25) is rejected, map it with `(x + 1) / 2`.
    name: argument name used in error messages.

  Returns:
    uint8 array of the same shape.

  Raises:
    ValueError: for float input that looks like [-1, 1] data or for
      unsupported dtypes.
  """
  arr = np.asarray(images)
  if arr.dtype == np.uint8:
    return arr
  if arr.dtype == np.bool_:
    return arr.astype(np.uint8) * 255
  if np.issubdtype(arr.dtype, np.integer):
    if arr.size and (arr.min() < 0 or arr.max() > 255):
      raise ValueError(f'{name}: integer values must be in [0, 255], got '
                       f'[{arr.min()}, {arr.max()}]')
    return arr.astype(np.uint8)
  if not np.issubdtype(arr.dtype, np.floating):
    raise ValueError(f'{name}: expected uint8 or float in [0, 1], got dtype '
                     f'{arr.dtype}')
  arr = arr.astype(np.float32)
  finite = arr[np.isfinite(arr)]
  if finite.size and finite.min() < -0.25:
    raise ValueError(f'{name}: float values must be in [0, 1], got minimum '
                     f'{finite.min():.3f} (for [-1, 1] data use (x + 1) / 2)')
  arr = np.nan_to_num(arr, nan=0.0, posinf=1.0, neginf=0.0)
  return np.round(np.clip(arr, 0.0, 1.0) * 255.0).astype(np.uint8)


def to_float01(images: ArrayLike, *, name: str = 'images') -> np.ndarray:
  """Like `to_uint8` but returns float32 in [0, 1] (uint8 / 255)."""
  arr = np.asarray(images)
  if np.issubdtype(arr.dtype, np.floating):
    to_uint8(arr[..., :1], name=name)  # Same range check, cheap.
    return np.clip(np.nan_to_num(arr.astype(np.float32)), 0.0, 1.0)
  return to_uint8(arr, name=name).astype(np.float32) / 255.0


def check_video(video: ArrayLike, name: str = 'video') -> np.ndarray:
  """Returns `video` as uint8 [T, H, W, 3]; raises ValueError otherwise."""
  arr = np.asarray(video)
  if arr.ndim != 4 or arr.shape[-1] != 3:
    raise ValueError(f'{name}: expected [T, H, W, 3], got shape {arr.shape}')
  return to_uint8(arr, name=name)


def _as_rgb(image: np.ndarray, name: str) -> np.ndarray:
  if image.ndim == 2:
    image = np.repeat(image[..., None], 3, axis=-1)
  if image.ndim != 3 or image.shape[-1] not in (1, 3, 4):
    raise ValueError(f'{name}: expected [H, W], [H, W, 1|3|4], got shape '
                     f'{image.shape}')
  if image.shape[-1] == 1:
    image = np.repeat(image, 3, axis=-1)
  return image


def save_png(image: ArrayLike, path: PathLike) -> pathlib.Path:
  """Writes one image as PNG (parent directories are created).

  Args:
    image: [H, W], [H, W, 3] or [H, W, 4]; uint8 or float in [0, 1].
    path: output file name.

  Returns:
    The path written.
  """
  from PIL import Image  # pylint: disable=g-import-not-at-top
  img = _as_rgb(to_uint8(image, name='image'), 'image')
  path = pathlib.Path(path)
  path.parent.mkdir(parents=True, exist_ok=True)
  Image.fromarray(np.ascontiguousarray(img)).save(path, format='PNG')
  return path


def _pad_even(frames: np.ndarray) -> np.ndarray:
  _, h, w, _ = frames.shape
  return np.pad(frames, ((0, 0), (0, h % 2), (0, w % 2), (0, 0)), mode='edge')


def save_video(frames: ArrayLike, path: PathLike, *, fps: float = 10.0,
               crf: int = 18) -> pathlib.Path:
  """Writes a video as `.mp4` (H.264) or `.gif`, chosen by the suffix.

  Args:
    frames: [T, H, W, 3] uint8 or float in [0, 1] (e.g. `draw_tracks` output).
    path: output file name ending in `.mp4` or `.gif`; parents are created.
    fps: frames per second (> 0).
    crf: H.264 constant rate factor for mp4 (lower = better, 18 ~ lossless
      to the eye).

  Returns:
    The path written. mp4 frames with odd H or W are padded to even size.

  Raises:
    ValueError: for a bad shape, fps or suffix.
  """
  frames = check_video(frames, 'frames')
  if not fps > 0:
    raise ValueError(f'fps must be > 0, got {fps}')
  if frames.shape[0] == 0:
    raise ValueError('frames: need at least one frame, got T = 0')
  path = pathlib.Path(path)
  suffix = path.suffix.lower()
  if suffix not in ('.mp4', '.gif'):
    raise ValueError(f'path must end in .mp4 or .gif, got {str(path)!r}')
  path.parent.mkdir(parents=True, exist_ok=True)
  import imageio_ffmpeg  # pylint: disable=g-import-not-at-top
  if suffix == '.mp4':
    frames = _pad_even(frames)
    options = dict(codec='libx264', pix_fmt_out='yuv420p',
                   output_params=['-crf', str(int(crf))])
  else:
    # One palette for the whole clip; every frame is kept (Pillow would
    # merge identical consecutive frames).
    options = dict(codec='gif', pix_fmt_out='pal8', output_params=[
        '-filter_complex',
        'split[a][b];[a]palettegen=stats_mode=full[p];'
        '[b][p]paletteuse=dither=none', '-loop', '0'])
  _, h, w, _ = frames.shape
  writer = imageio_ffmpeg.write_frames(
      str(path), (w, h), fps=fps, quality=None, pix_fmt_in='rgb24',
      macro_block_size=1, ffmpeg_log_level='error', **options)
  writer.send(None)
  for frame in frames:
    writer.send(np.ascontiguousarray(frame))
  writer.close()
  return path


def read_video(path: PathLike) -> np.ndarray:
  """Reads an `.mp4` or `.gif` back as uint8 [T, H, W, 3] (for checks)."""
  path = pathlib.Path(path)
  suffix = path.suffix.lower()
  if suffix == '.gif':
    from PIL import Image, ImageSequence  # pylint: disable=g-import-not-at-top
    with Image.open(path) as im:
      return np.stack([np.asarray(f.convert('RGB'))
                       for f in ImageSequence.Iterator(im)])
  if suffix == '.mp4':
    import imageio_ffmpeg  # pylint: disable=g-import-not-at-top
    reader = imageio_ffmpeg.read_frames(str(path))
    meta = next(reader)
    w, h = meta['size']
    frames = [np.frombuffer(b, np.uint8).reshape(h, w, 3) for b in reader]
    return np.stack(frames)
  raise ValueError(f'path must end in .mp4 or .gif, got {str(path)!r}')


def configure_mediapy() -> None:
  """Points mediapy at imageio-ffmpeg's bundled binary if PATH has none."""
  import mediapy  # pylint: disable=g-import-not-at-top
  if shutil.which('ffmpeg') is None:
    import imageio_ffmpeg  # pylint: disable=g-import-not-at-top
    mediapy.set_ffmpeg(imageio_ffmpeg.get_ffmpeg_exe())


def show_video(frames: ArrayLike, *, fps: float = 10.0, **kwargs) -> Any:
  """`mediapy.show_video` for uint8/float videos (scrubbable in notebooks).

  Args:
    frames: [T, H, W, 3] uint8 or float in [0, 1].
    fps: frames per second.
    **kwargs: passed to `mediapy.show_video` (e.g. `title`, `height`,
      `codec='gif'`).

  Returns:
    Whatever `mediapy.show_video` returns (None, or HTML with return_html).
  """
  import mediapy  # pylint: disable=g-import-not-at-top
  configure_mediapy()
  return mediapy.show_video(check_video(frames, 'frames'), fps=fps, **kwargs)


def show_images(images: Sequence[ArrayLike], **kwargs) -> Any:
  """`mediapy.show_images` for uint8/float images (one row)."""
  import mediapy  # pylint: disable=g-import-not-at-top
  return mediapy.show_images([to_uint8(i) for i in images], **kwargs)
