"""The tfds feature structure of Kubric MOVi-E (for writing fake data in tests).

Split out of `kubric.py`, which re-exports `movi_e_features`.
"""

NUM_FRAMES = 24


def movi_e_features(num_frames: int = NUM_FRAMES, height: int = 256,
                    width: int = 256):
  """The tfds feature structure of MOVi-E (names, dtypes, shapes).

  As published by Kubric (challenges/movi, MOVi-E 1.0.0); used to write fake
  MOVi-E data in tests. s = num_frames, h = height, w = width.
  """
  import tensorflow as tf  # pylint: disable=g-import-not-at-top
  import tensorflow_datasets as tfds  # pylint: disable=g-import-not-at-top
  f = tfds.features
  s, h, w = num_frames, height, width
  categories = ['Action Figures', 'Bag', 'Board Games',
                'Bottles and Cans and Cups', 'Camera', 'Car Seat',
                'Consumer Goods', 'Hat', 'Headphones', 'Keyboard', 'Legos',
                'Media Cases', 'Mouse', 'None', 'Shoe', 'Stuffed Toys', 'Toys']
  instance = {
      'mass': tf.float32, 'friction': tf.float32, 'restitution': tf.float32,
      'positions': f.Tensor(shape=(s, 3), dtype=tf.float32),
      'quaternions': f.Tensor(shape=(s, 4), dtype=tf.float32),
      'velocities': f.Tensor(shape=(s, 3), dtype=tf.float32),
      'angular_velocities': f.Tensor(shape=(s, 3), dtype=tf.float32),
      'bboxes_3d': f.Tensor(shape=(s, 8, 3), dtype=tf.float32),
      'image_positions': f.Tensor(shape=(s, 2), dtype=tf.float32),
      'bboxes': f.Sequence(f.BBoxFeature()),
      'bbox_frames': f.Sequence(f.Tensor(shape=(), dtype=tf.int32)),
      'visibility': f.Tensor(shape=(s,), dtype=tf.uint16),
      'asset_id': f.Text(),
      'category': f.ClassLabel(names=categories),
      'scale': tf.float32,
      'is_dynamic': tf.bool,
  }
  range2 = f.Tensor(shape=(2,), dtype=tf.float32)
  return f.FeaturesDict({
      'metadata': {
          'video_name': f.Text(), 'width': tf.int32, 'height': tf.int32,
          'num_frames': tf.int32, 'num_instances': tf.uint16,
          'depth_range': range2, 'forward_flow_range': range2,
          'backward_flow_range': range2,
      },
      'background': f.Text(),
      'instances': f.Sequence(feature=instance),
      'camera': {
          'focal_length': tf.float32, 'sensor_width': tf.float32,
          'field_of_view': tf.float32,
          'positions': f.Tensor(shape=(s, 3), dtype=tf.float32),
          'quaternions': f.Tensor(shape=(s, 4), dtype=tf.float32),
      },
      'events': {'collisions': f.Sequence({
          'instances': f.Tensor(shape=(2,), dtype=tf.uint16),
          'frame': tf.int32, 'force': tf.float32,
          'position': f.Tensor(shape=(3,), dtype=tf.float32),
          'image_position': f.Tensor(shape=(2,), dtype=tf.float32),
          'contact_normal': f.Tensor(shape=(3,), dtype=tf.float32),
      })},
      'video': f.Video(shape=(s, h, w, 3)),
      'segmentations': f.Sequence(f.Image(shape=(h, w, 1), dtype=tf.uint8),
                                  length=s),
      'forward_flow': f.Sequence(f.Tensor(shape=(h, w, 2), dtype=tf.uint16),
                                 length=s),
      'backward_flow': f.Sequence(f.Tensor(shape=(h, w, 2), dtype=tf.uint16),
                                  length=s),
      'depth': f.Sequence(f.Image(shape=(h, w, 1), dtype=tf.uint16),
                          length=s),
      'normal': f.Video(shape=(s, h, w, 3), dtype=tf.uint16),
      'object_coordinates': f.Video(shape=(s, h, w, 3), dtype=tf.uint16),
  })
