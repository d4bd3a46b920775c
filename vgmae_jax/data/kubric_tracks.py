# Copyright 2026 The vgmae_jax Authors.
#
# Licensed under the Apache License, Version 2.0 (the "License");
# you may not use this file except in compliance with the License.
# You may obtain a copy of the License at
#
#     http://www.apache.org/licenses/LICENSE-2.0
#
# Unless required by applicable law or agreed to in writing, software
# distributed under the License is distributed on an "AS IS" BASIS,
# WITHOUT WARRANTIES OR CONDITIONS OF ANY KIND, either express or implied.
# See the License for the specific language governing permissions and
# limitations under the License.

"""Point tracks from the Kubric MOVi-E annotations (numpy, no TensorFlow).

`compute_tracks` turns one decoded MOVi-E example (`kubric.py` reads them)
into a TAP-Vid-layout dict. How tracks are computed (after the TAP-Vid
reference's Kubric pipeline, in our own numpy code; the reference's random
crop is not applied here):

1. Query sampling, biased toward objects: pixels on a grid of stride
   `sampling_stride` in (t, y, x) with a random offset per axis (frame 0 only
   with `query_frame0=True`). Each segment present on the grid (0 = background,
   k = instance k-1) gets an equal share of the tracks still needed, visiting
   segments from the smallest, capped at `max_sampled_frac` of its grid
   points; points are drawn uniformly with replacement within a segment.
   Small objects are thus sampled far more densely than the background.
   (Addition: if the caps leave fewer than `num_tracks`, the rest is drawn
   uniformly from all grid points, so N is always `num_tracks`; the reference
   assumes this never happens, which holds for full-size MOVi-E videos.)
   A query is the pixel centre (t, i + 0.5, j + 0.5).
2. 3-D point: on an object, the pixel's `object_coordinates` (uint16 / 65535
   - 0.5, coordinates in the object's unit box) are mapped to world space on
   every frame by the affine map that takes the unit box corners
   product([-.5, .5], [-.5, .5], [-.5, .5]) to `instances/bboxes_3d[t]` (least
   squares, exact for a box). On the background (static), the pixel is
   back-projected with the metric depth (`depth` is the distance to the
   camera centre, uint16 mapped to `metadata/depth_range`) and stays fixed.
3. Projection: Blender camera (looks along its local -z, y up) with
   camera-to-world rotation from `camera/quaternions` (w, x, y, z) and
   position `camera/positions`; normalised focal fx = focal_length /
   sensor_width (horizontal sensor fit), fy = fx * W / H (the reference writes
   fx * H / W; the same for MOVi's square frames), principal point at the
   centre; raster pixels x = u * W, y = v * H.
4. Occlusion (True = occluded) if behind the camera, outside [0, W] x [0, H],
   if the largest depth of the 2x2 pixels around the point is below 0.99 x the
   point's distance to the camera, or if none of those 4 pixels has the
   point's segment id. With `use_normals`, an object point is also occluded
   where its surface normal (the query pixel's `normal`, rotated with the
   object's quaternions) faces away from the camera, unless the normal map is
   rough around the query (more than 2 of the 4 diagonal neighbours differ by
   over 0.05) or the query itself faces away.
5. Simplification: a track is set visible at its own query frame (the query
   pixel is visible by construction; the depth test can disagree at depth
   edges because of uint16 quantisation). This never changes 'strided'
   metrics, where the query frame is not scored.

Output of `compute_tracks`: {'video': uint8 [T, H, W, 3], 'points': float32
[N, T, 2] (x, y) / (W, H) (in [0, 1] inside the frame, outside it when the
point leaves the frame), 'occluded': bool [N, T], 'query_points': float32
[N, 3] (t, y, x) raster pixels, 'segment_ids': int32 [N], 'video_name': str,
'query_reprojection_error': float32 [N], the pixel distance between each track
at its query frame and the query pixel centre}. That error is a check of the
conventions above on real data: it stays well below 1 px (object coordinate
and depth quantisation) when they are right, and is large when they are not.
"""

import itertools
from typing import Any, Dict, Mapping, Optional

import numpy as np

_UINT16_MAX = 65535.0
_UNIT_BOX = np.array(list(itertools.product([-.5, .5], [-.5, .5], [-.5, .5])),
                     np.float64)  # [8, 3], corner index 4 * ix + 2 * iy + iz

# Features `compute_tracks` reads (tfds PartialDecoding spec).
TRACK_FEATURES = {
    'video': True, 'segmentations': True, 'depth': True,
    'object_coordinates': True, 'normal': True,
    'metadata': {'video_name', 'depth_range'},
    'camera': {'focal_length', 'sensor_width', 'positions', 'quaternions'},
    'instances': {'bboxes_3d', 'quaternions'},
}


def quaternion_to_matrix(quaternions: np.ndarray) -> np.ndarray:
  """Rotation matrices [..., 3, 3] from quaternions [..., 4] as (w, x, y, z)."""
  q = np.asarray(quaternions, np.float64)
  q = q / np.linalg.norm(q, axis=-1, keepdims=True)
  w, x, y, z = np.moveaxis(q, -1, 0)
  return np.stack([
      1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y),
      2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x),
      2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y),
  ], axis=-1).reshape(q.shape[:-1] + (3, 3))


def allocate_tracks(counts: np.ndarray, num_tracks: int,
                    max_sampled_frac: float) -> np.ndarray:
  """Tracks per segment: equal shares from the smallest segment, capped.

  Args:
    counts: int [S], grid points available per segment (0 for absent ones).
    num_tracks: total number of tracks wanted.
    max_sampled_frac: at most round(frac * count) tracks from a segment.

  Returns:
    int [S] tracks per segment (sum <= num_tracks; absent segments get 0).
  """
  counts = np.asarray(counts)
  present = np.nonzero(counts > 0)[0]
  out = np.zeros(counts.shape, np.int64)
  remaining = int(num_tracks)
  order = present[np.argsort(counts[present], kind='stable')]
  for i, seg in enumerate(order):
    want = int(np.round(remaining / (len(order) - i)))
    take = min(want, int(np.round(counts[seg] * max_sampled_frac)))
    out[seg] = take
    remaining -= take
  return out


def _sample_queries(seg, num_tracks, rng, stride, max_frac, frame0):
  """Samples (t, i, j) integer pixels on a random grid; returns [N, 3]."""
  num_frames, height, width = seg.shape
  offsets = rng.integers(0, stride, size=3)
  frames = np.array([0]) if frame0 else np.arange(offsets[0], num_frames,
                                                  stride)
  if frames.size == 0:
    frames = np.array([0])
  rows = np.arange(offsets[1], height, stride)
  cols = np.arange(offsets[2], width, stride)
  grid = np.stack(np.meshgrid(frames, rows, cols, indexing='ij'),
                  -1).reshape(-1, 3)
  grid_seg = seg[grid[:, 0], grid[:, 1], grid[:, 2]].astype(np.int64)
  counts = np.bincount(grid_seg)
  per_seg = allocate_tracks(counts, num_tracks, max_frac)
  chosen = []
  for s in np.nonzero(per_seg)[0]:
    members = np.nonzero(grid_seg == s)[0]
    chosen.append(members[rng.integers(0, members.size, size=per_seg[s])])
  short = num_tracks - int(per_seg.sum())
  if short > 0:
    chosen.append(rng.integers(0, grid.shape[0], size=short))
  return grid[np.concatenate(chosen)] if chosen else grid[:0]


def _camera_model(camera, height, width):
  """Per-frame camera-to-world rotation [T,3,3], position [T,3], fx, fy."""
  fx = float(camera['focal_length']) / float(camera['sensor_width'])
  fy = fx * width / height
  rot = quaternion_to_matrix(camera['quaternions'])
  return rot, np.asarray(camera['positions'], np.float64), fx, fy


def project_to_raster(points: np.ndarray, rot: np.ndarray, pos: np.ndarray,
                      fx: float, fy: float, height: int, width: int):
  """Projects world points through a Kubric (Blender) camera.

  Args:
    points: [N, T, 3] world positions per frame.
    rot: [T, 3, 3] camera-to-world rotations (`quaternion_to_matrix` of
      `camera/quaternions`); the camera looks along its local -z, y up.
    pos: [T, 3] camera positions.
    fx, fy: normalised focal lengths (focal_length / sensor_width, x W / H).
    height, width: image size in pixels.

  Returns:
    (xy [N, T, 2] raster pixels (x right, y down), in_front bool [N, T]).
  """
  cam = np.einsum('tji,ntj->nti', rot, points - pos[None])  # R^T (P - c)
  forward = -cam[..., 2]
  in_front = forward > 0
  safe = np.where(in_front, forward, 1.0)
  u = 0.5 + fx * cam[..., 0] / safe
  v = 0.5 - fy * cam[..., 1] / safe
  return np.stack([u * width, v * height], axis=-1), in_front


def _unit_box_to_world(bboxes_3d):
  """Affine maps [K, T, 4, 3] taking [unit-box coords, 1] to world space."""
  design = np.concatenate([_UNIT_BOX, np.ones((8, 1))], axis=1)  # [8, 4]
  pinv = np.linalg.pinv(design)  # [4, 8], least squares for every frame
  return np.einsum('ac,ktcd->ktad', pinv, np.asarray(bboxes_3d, np.float64))


def _neighbours(xy, height, width):
  """Rows / cols of the 2x2 pixels around raster points: two [N, T, 4]."""
  x0 = np.floor(xy[..., 0] - 0.5).astype(np.int64)
  y0 = np.floor(xy[..., 1] - 0.5).astype(np.int64)
  cols = np.stack([x0, x0 + 1, x0, x0 + 1], -1)
  rows = np.stack([y0, y0, y0 + 1, y0 + 1], -1)
  return np.clip(rows, 0, height - 1), np.clip(cols, 0, width - 1)


def _normal_trusted(normals, t, i, j):
  """True where at most 2 of the 4 diagonal neighbours' normals differ.

  `normals` is the raw uint16 [T, H, W, 3] map; borders repeat edge pixels.
  """
  _, height, width, _ = normals.shape
  centre = normals[t, i, j] / _UINT16_MAX * 2.0
  rough = np.zeros(t.shape, np.int64)
  for di in (-1, 1):
    for dj in (-1, 1):
      other = normals[t, np.clip(i + di, 0, height - 1),
                      np.clip(j + dj, 0, width - 1)] / _UINT16_MAX * 2.0
      rough += np.sum((other - centre) ** 2, axis=-1) > 0.05 * 0.05
  return rough <= 2


def compute_tracks(example: Mapping[str, Any], num_tracks: int,
                   rng: np.random.Generator, *,
                   num_frames: Optional[int] = None,
                   query_frame0: bool = False,
                   sampling_stride: int = 4,
                   max_sampled_frac: float = 0.1,
                   use_normals: bool = True) -> Dict[str, Any]:
  """Point tracks for one MOVi-E example (see the module docstring).

  Args:
    example: one decoded tfds example (numpy, as from `tfds.as_numpy`) with at
      least the `TRACK_FEATURES`: 'video' uint8 [T, H, W, 3], 'segmentations'
      uint8 [T, H, W, 1], 'depth' uint16 [T, H, W, 1], 'object_coordinates'
      uint16 [T, H, W, 3], 'normal' uint16 [T, H, W, 3] (if `use_normals`),
      'metadata' {'depth_range' [2], 'video_name'}, 'camera' {'focal_length',
      'sensor_width', 'positions' [T, 3], 'quaternions' [T, 4]}, 'instances'
      {'bboxes_3d' [K, T, 8, 3], 'quaternions' [K, T, 4]}.
    num_tracks: N, the number of tracks (e.g. 256 eval, 16 train).
    rng: numpy random generator for the query sampling.
    num_frames: keep only the first `num_frames` frames (None: all).
    query_frame0: sample every query on frame 0 (tracks visible at frame 0,
      as used for readout training).
    sampling_stride: grid stride of the query sampling, in frames and pixels.
    max_sampled_frac: cap of tracks per segment, as a fraction of its grid
      points.
    use_normals: add the surface-normal facing-away occlusion test.

  Returns:
    The TAP-Vid-layout dict described in the module docstring.
  """
  a = _read_annotations(example, num_frames, use_normals)
  nf, height, width = a['seg'].shape
  query = _sample_queries(a['seg'], num_tracks, rng, sampling_stride,
                          max_sampled_frac, query_frame0)  # [N, 3] ints
  qt, qi, qj = query.T
  seg_id = a['seg'][qt, qi, qj]
  if seg_id.size and seg_id.max() > a['bboxes'].shape[0]:
    raise ValueError(f'segment id {seg_id.max()} has no instance (only '
                     f'{a["bboxes"].shape[0]} instances).')
  rot, pos, fx, fy = _camera_model(a['camera'], height, width)
  world = _world_points(a, query, seg_id, rot, pos, fx, fy)
  tracks, in_front = project_to_raster(world, rot, pos, fx, fy, height, width)
  occluded = _occluded(a, world, tracks, in_front, seg_id, pos)
  on_obj = seg_id > 0
  if use_normals and np.any(on_obj):
    idx = np.nonzero(on_obj)[0]
    occluded[idx] |= _facing_away(np.asarray(example['normal'])[:nf],
                                  a['obj_quats'], query[idx], seg_id[idx],
                                  world[idx], pos)

  occluded[np.arange(query.shape[0]), qt] = False
  at_query = tracks[np.arange(query.shape[0]), qt]
  reproj_err = np.linalg.norm(at_query - np.stack([qj, qi], -1) - 0.5, axis=-1)
  scale = np.array([width, height], np.float64)
  return {
      'video': a['video'],
      'points': (tracks / scale).astype(np.float32),
      'occluded': occluded,
      'query_points': np.stack([qt, qi + 0.5, qj + 0.5], -1).astype(np.float32),
      'segment_ids': seg_id.astype(np.int32),
      'query_reprojection_error': reproj_err.astype(np.float32),
      'video_name': _as_str(example['metadata'].get('video_name', '')),
  }


def _read_annotations(example, num_frames, use_normals):
  """The first `num_frames` of each annotation compute_tracks reads, checked
  and decoded: video, seg (int64 [T, H, W]), metric depth (float64 distance
  to the camera, [T, H, W]), obj_coords (uint16 [T, H, W, 3]), camera,
  bboxes [K, T, 8, 3], obj_quats [K, T, 4]."""
  for key in ('video', 'segmentations', 'depth', 'object_coordinates',
              'metadata', 'camera', 'instances') + (('normal',) *
                                                      use_normals):
    if key not in example:
      raise KeyError(f'MOVi-E example lacks feature {key!r}; has '
                     f'{sorted(example)}.')
  t_all = example['video'].shape[0]
  nf = t_all if num_frames is None else int(num_frames)
  if not 1 <= nf <= t_all:
    raise ValueError(f'num_frames must be in [1, {t_all}], got {num_frames}.')
  video = np.asarray(example['video'])[:nf]
  seg = np.asarray(example['segmentations'])[:nf, ..., 0].astype(np.int64)
  lo, hi = np.asarray(example['metadata']['depth_range'], np.float64)
  depth = np.asarray(example['depth'])[:nf, ..., 0]
  depth = lo + depth / _UINT16_MAX * (hi - lo)  # metric distance to camera
  obj_coords = np.asarray(example['object_coordinates'])[:nf]  # uint16
  camera = {k: np.asarray(v)[:nf] if np.ndim(v) else v
            for k, v in example['camera'].items()}
  bboxes = np.asarray(example['instances']['bboxes_3d'])[:, :nf]
  obj_quats = np.asarray(example['instances']['quaternions'])[:, :nf]
  _, height, width = seg.shape
  for name, arr, shape in (('segmentations', seg, (nf, height, width)),
                           ('depth', depth, (nf, height, width)),
                           ('object_coordinates', obj_coords,
                            (nf, height, width, 3)),
                           ('video', video, (nf, height, width, 3))):
    if arr.shape != shape:
      raise ValueError(f'MOVi-E {name!r} must have shape {shape}, got '
                       f'{arr.shape}.')
  return {'video': video, 'seg': seg, 'depth': depth,
          'obj_coords': obj_coords, 'camera': camera, 'bboxes': bboxes,
          'obj_quats': obj_quats}


def _world_points(a, query, seg_id, rot, pos, fx, fy):
  """World positions [N, T, 3] of the queried points (module docstring,
  step 2): object points follow their instance's box, background points are
  back-projected once and stay fixed."""
  nf, height, width = a['seg'].shape
  qt, qi, qj = query.T
  world = np.zeros((query.shape[0], nf, 3))
  on_obj = seg_id > 0
  if np.any(on_obj):
    affine = _unit_box_to_world(a['bboxes'])[seg_id[on_obj] - 1]  # [n,T,4,3]
    local = a['obj_coords'][qt[on_obj], qi[on_obj], qj[on_obj]]
    local = local / _UINT16_MAX - 0.5  # unit-box coordinates
    local_h = np.concatenate([local, np.ones_like(local[:, :1])], -1)
    world[on_obj] = np.einsum('na,ntad->ntd', local_h, affine)
  bg = ~on_obj
  if np.any(bg):
    u = (qj[bg] + 0.5) / width
    v = (qi[bg] + 0.5) / height
    ray = np.stack([(u - 0.5) / fx, -(v - 0.5) / fy, -np.ones_like(u)], -1)
    ray /= np.linalg.norm(ray, axis=-1, keepdims=True)
    cam_pt = ray * a['depth'][qt[bg], qi[bg], qj[bg]][:, None]
    world_pt = np.einsum('nij,nj->ni', rot[qt[bg]], cam_pt) + pos[qt[bg]]
    world[bg] = world_pt[:, None, :]
  return world


def _occluded(a, world, tracks, in_front, seg_id, pos):
  """bool [N, T] (module docstring, step 4 without the normals): behind the
  camera, outside the image, under the surface or on another segment."""
  seg, depth = a['seg'], a['depth']
  nf, height, width = seg.shape
  dist = np.linalg.norm(world - pos[None], axis=-1)
  rows, cols = _neighbours(tracks, height, width)
  frame = np.arange(nf)[None, :, None]
  surface = np.max(depth[frame, rows, cols], axis=-1)
  same_seg = np.any(seg[frame, rows, cols] == seg_id[:, None, None], axis=-1)
  inside = ((tracks[..., 0] >= 0) & (tracks[..., 0] <= width)
            & (tracks[..., 1] >= 0) & (tracks[..., 1] <= height))
  return ~in_front | ~inside | (surface < 0.99 * dist) | ~same_seg


def _facing_away(normals, obj_quats, query, seg_id, world, pos):
  """bool [n, T] for n object points: the surface normal at the query pixel,
  moved with its instance, faces away from the camera (unless the normal map
  is rough around the query or the query itself faces away).

  Args:
    normals: uint16 [T, H, W, 3] normal map; obj_quats: [K, T, 4].
    query: int [n, 3] (t, i, j); seg_id: [n] (> 0); world: [n, T, 3];
    pos: [T, 3] camera positions.
  """
  qt, qi, qj = query.T
  n = query.shape[0]
  obj_rot = quaternion_to_matrix(obj_quats)[seg_id - 1]  # [n, T, 3, 3]
  # World normal at the query pixel and frame.
  n_query = normals[qt, qi, qj] / _UINT16_MAX * 2.0 - 1.0
  r_query = obj_rot[np.arange(n), qt]
  n_local = np.einsum('nji,nj->ni', r_query, n_query)  # R_q^T n
  n_world = np.einsum('ntij,nj->nti', obj_rot, n_local)
  away = np.sum(n_world * (world - pos[None]), axis=-1) > 0
  away &= ~away[np.arange(n), qt][:, None]
  away &= _normal_trusted(normals, qt, qi, qj)[:, None]
  return away


def _as_str(value) -> str:
  return value.decode('utf-8') if isinstance(value, bytes) else str(value)
