"""Input data: synthetic scenes, video files, Kubric MOVi-E and pipelines."""
