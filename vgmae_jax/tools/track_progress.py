"""Progress lines of a tracking run: windows done, time taken and left.

`with_progress` wraps a Gaussian predictor (one window per call, or a
`windows.WindowGroupPredictor`) so that `windows.track_long_video` reports
as it goes: about every 10 % of the windows, and after the last, one line
`tracking: window(s) d/t (T frames, e s, about l s left)` (the time left at
the rate so far; the first call's compile makes it an overestimate early
on). `track_video` uses it on every video longer than a few windows.
"""
import sys
import time
from typing import Any, Callable

import jax

from vgmae_jax.tracking import windows


def _progress_line(done: int, total: int, num_frames: int, elapsed: float,
                   unit: str) -> str:
  """'tracking: <unit> d/t (T frames, e s, about l s left)'."""
  left = elapsed / max(done, 1) * (total - done)
  return (f'tracking: {unit} {done}/{total} ({num_frames} frames, '
          f'{elapsed:.0f} s, about {left:.0f} s left)')


def with_progress(predictor: Any, num_frames: int, window: int, *,
                  min_windows: int = 5, every: int = 0,
                  write: Callable[[str], None] | None = None) -> Any:
  """Wraps a Gaussian predictor so that it reports tracking progress.

  Args:
    predictor: window [k, S, S, 3] -> Gaussians (`make_gaussian_predictor`),
      or a `windows.WindowGroupPredictor` (then one line per group call,
      about every 10 % on long videos, and always after the last).
    num_frames: T, the video length.
    window: k, the model's window.
    min_windows: report only when the video needs at least this many
      windows (short videos stay quiet).
    every: report every this many windows (0 = about every 10 %).
    write: sink for the lines (default: stderr).

  Returns:
    The predictor (unchanged when the video is short). Each line gives the
    windows done, the elapsed time and the time left at that rate.
  """
  total = len(windows.window_starts(int(num_frames), int(window)))
  if total < min_windows:
    return predictor
  every = every or max(1, -(-total // 10))  # ceil: <= 10 lines + the last
  write = write or (lambda line: print(line, file=sys.stderr, flush=True))
  state = {'calls': 0, 'done': 0, 'reported': 0, 'start': time.time()}

  if isinstance(predictor, windows.WindowGroupPredictor):
    sizes = windows.group_sizes(total, predictor.group_size)

    def predict_group(clips, shared, carry):
      out = predictor.predict_group(clips, shared, carry)
      jax.block_until_ready(out)
      count = sizes[min(state['calls'], len(sizes) - 1)][0]
      state['calls'] += 1
      state['done'] = min(state['done'] + count, total)
      if (state['done'] - state['reported'] >= every
          or state['done'] == total):
        state['reported'] = state['done']
        write(_progress_line(state['done'], total, num_frames,
                             time.time() - state['start'], 'windows'))
      return out

    return windows.WindowGroupPredictor(predict_group, predictor.group_size)

  def predict(clip):
    out = predictor(clip)
    state['calls'] += 1
    calls = state['calls']
    if calls % every == 0 or calls == total:
      write(_progress_line(min(calls, total), total, num_frames,
                           time.time() - state['start'], 'window'))
    return out

  return predict
