"""Commands (`python -m vgmae_jax.tools.<name>`) that nothing in the package
imports, and their helper modules.

  track_video            points tracked on your own video
  export                 a training checkpoint as a release .npz + .json
  convert_authors        the authors' released checkpoints as release files
                         (key mapping: authors_keys)
  encode_clip_shards     videos pre-decoded into JPEG shards for training
  paper_tables           the paper's Tables 1-3 at small scale (cells and
                         the tables.md writer: table_cells)
  paired_difference      is tracker a better than b on the same videos?
  gaussian_motion_probe  do a pretrained model's Gaussians move with the
                         content?
  readout_motion_probe   does a trained readout predict the motion within a
                         window?
  tracking_ceiling       what limits zero-shot tracking: the model's motion
                         or the tracker (true-motion oracle Gaussians)?
  track_progress         progress lines of a long tracking run (track_video)
"""
