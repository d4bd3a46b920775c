"""Image conversion, video / image files and notebook display.

`to_uint8` / `to_float01` / `check_video` convert and check images [H, W, 3]
(or [H, W], [H, W, 4]) and videos [T, H, W, 3], uint8 in [0, 255] or float
in [0, 1] (JAX arrays are accepted). Files:
  * `.mp4`: H.264 (yuv420p) written by `mediapy.VideoWriter`, through the
    ffmpeg binary bundled with `imageio-ffmpeg` (set once, on import, for
    all of mediapy: no system ffmpeg is needed). yuv420p needs even frame
    sizes, so odd heights/widths are padded by one replicated edge pixel.
  * `.gif`: the same writer, one palette per clip, looping forever.
  * `.png`: Pillow.
`read_video` reads mp4 with `imageio_ffmpeg.read_frames`, not mediapy:
mediapy 1.2.7's reader passes ffmpeg's `-vsync`, which the ffmpeg 9 that
imageio-ffmpeg 0.8 bundles no longer accepts (open upstream: google/mediapy
pull request 88). GIFs are read by Pillow.
`show_video` / `show_images` display in a notebook (mediapy).
"""
import os
import pathlib
from typing import Any, Sequence

import imageio_ffmpeg
import mediapy
import numpy as np
from PIL import Image
from PIL import ImageSequence

ArrayLike = Any
PathLike = str | os.PathLike

# One ffmpeg everywhere (it has libx264 and the GIF palette filters).
mediapy.set_ffmpeg(imageio_ffmpeg.get_ffmpeg_exe())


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
  img = _as_rgb(to_uint8(image, name='image'), 'image')
  path = pathlib.Path(path)
  path.parent.mkdir(parents=True, exist_ok=True)
  Image.fromarray(np.ascontiguousarray(img)).save(path, format='PNG')
  return path


def _pad_even(frames: np.ndarray) -> np.ndarray:
  _, h, w, _ = frames.shape
  return np.pad(frames, ((0, 0), (0, h % 2), (0, w % 2), (0, 0)), mode='edge')


def open_video_writer(path: PathLike, height: int, width: int, *,
                      fps: float = 10.0, crf: int = 18) -> mediapy.VideoWriter:
  """A `mediapy.VideoWriter` for `.mp4` (H.264) or `.gif`, by the suffix.

  Use it as a context manager and `add_image` uint8 [height, width, 3]
  frames; `save_video` writes a whole video through it.

  Args:
    path: output file name ending in `.mp4` or `.gif`; parents are created.
    height, width: frame size; both even for mp4 (yuv420p).
    fps: frames per second (> 0).
    crf: H.264 constant rate factor for mp4 (lower = better, 18 ~ lossless
      to the eye).

  Raises:
    ValueError: for a bad suffix, fps or odd mp4 frame size.
  """
  if not fps > 0:
    raise ValueError(f'fps must be > 0, got {fps}')
  path = pathlib.Path(path)
  suffix = path.suffix.lower()
  if suffix not in ('.mp4', '.gif'):
    raise ValueError(f'path must end in .mp4 or .gif, got {str(path)!r}')
  path.parent.mkdir(parents=True, exist_ok=True)
  if suffix == '.mp4':
    if height % 2 or width % 2:
      raise ValueError(f'height, width: an mp4 (yuv420p) needs even frame '
                       f'sizes, got {height}x{width} (pad by one edge pixel, '
                       f'as save_video does)')
    options = dict(codec='h264', crf=int(crf), encoded_format='yuv420p')
  else:
    # One palette for the whole clip (mediapy's palettegen / paletteuse);
    # ffmpeg keeps every frame (Pillow would merge identical ones).
    options = dict(codec='gif')
    if path.suffix != '.gif':
      raise ValueError(f'a GIF path must end in lower-case .gif (mediapy), '
                       f'got {str(path)!r}')
  return mediapy.VideoWriter(path, (int(height), int(width)), fps=float(fps),
                             **options)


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
  if frames.shape[0] == 0:
    raise ValueError('frames: need at least one frame, got T = 0')
  if pathlib.Path(path).suffix.lower() == '.mp4':
    frames = _pad_even(frames)
  _, h, w, _ = frames.shape
  with open_video_writer(path, h, w, fps=fps, crf=crf) as writer:
    for frame in frames:
      writer.add_image(np.ascontiguousarray(frame))
  return writer.path


def read_video(path: PathLike) -> np.ndarray:
  """Reads an `.mp4` or `.gif` back as uint8 [T, H, W, 3] (for checks)."""
  path = pathlib.Path(path)
  suffix = path.suffix.lower()
  if suffix == '.gif':
    with Image.open(path) as im:
      return np.stack([np.asarray(f.convert('RGB'))
                       for f in ImageSequence.Iterator(im)])
  if suffix == '.mp4':
    reader = imageio_ffmpeg.read_frames(str(path))
    meta = next(reader)
    w, h = meta['size']
    frames = [np.frombuffer(b, np.uint8).reshape(h, w, 3) for b in reader]
    return np.stack(frames)
  raise ValueError(f'path must end in .mp4 or .gif, got {str(path)!r}')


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
  return mediapy.show_video(check_video(frames, 'frames'), fps=fps, **kwargs)


def show_images(images: Sequence[ArrayLike], **kwargs) -> Any:
  """`mediapy.show_images` for uint8/float images (one row)."""
  return mediapy.show_images([to_uint8(i) for i in images], **kwargs)
