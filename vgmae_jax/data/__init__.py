"""Input data: synthetic and real-photo videos, video files, Kubric MOVi-E
and pipelines.

Modules (imported explicitly; importing this package imports nothing heavy):
  synthetic          procedural videos with ground-truth tracks (numpy only):
                     generate_video, generate_split, split_seed
  synthetic_textures the scenes' textures (sample_texture, texture_colour)
  synthetic_builder  tfds builder SyntheticVideos, load_synthetic,
                     load_synthetic_arrays, synthetic_tracks_iterator
  photo_scenes       real photos under a moving camera, exact tracks (numpy):
                     generate_video, generate_split (warps in photo_warps)
  photo_sets         config -> photo videos for every consumer
                     (training_videos, load_config_arrays, photo_eval_videos)
  photo_builder      tfds builder PhotoVideos, read_split
  tfds_builds        what the two tfds builders share (features, prepare)
  video_files        mp4/... readers: list_video_files, load_clip,
                     video_clip_generator, create_video_files_dataset
  clip_shards        pre-decoded videos (JPEG frames in ArrayRecord shards):
                     ClipShards, load_clip, the record format
  kubric             MOVi-E pretraining clips and point tracks (tfds)
  transforms         numpy / tf video ops (temporal sample, resize, crops, ...)
  positions          the position rule of the random-access datasets
  file_batches       batches decoded from files ('video_files', 'clip_shards')
  input_pipeline     create_pretrain_iterator, create_eval_clips,
                     create_eval_tracks (numpy batches out)
"""
