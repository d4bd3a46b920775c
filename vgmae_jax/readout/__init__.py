"""The supervised tracking readout (paper section 5) on a pretrained encoder.

Modules (imported explicitly):
  predict  create_model, load_readout, predict_readout (whole videos,
           chained windows), held-out TAP-Vid scoring
  trainer  readout_loss, train_step, train_and_evaluate, the LR sweep;
           `python -m vgmae_jax.readout.trainer` (configs/readout.py)
The model itself is `vgmae_jax.models.readout.TrackingModel`.
"""
