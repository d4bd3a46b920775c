"""Training: what pretraining and the readout share, and the pretrainer.

Modules (imported explicitly; this package imports nothing itself):
  train_state     TrainState, create_optimizer, create_train_state,
                  abstract_train_state, step_rngs, load_init_params
  loop            run_steps (the loop shared with the readout), StepTimer
  trainer         the pretraining steps and train_and_evaluate
  losses          pretraining losses (photometric, pyramid, pixel MAE)
  delta_head      the delta head's learning rate and init_from rescale
  grad_accum      micro-batch gradient accumulation
  finite_guard    non-finite update checks ('stop' / 'skip')
  checkpointing   the only Orbax import: Checkpointer (digest-checked
                  restores), export_npz, load_npz
  checkpoint_digests  digest records and their checks, release-file
                  digests (no Orbax)
  interruptions   PreemptionWatcher (SIGTERM, multi-host sync point)
  sharding        mesh, replicated / data shardings, batch placement
  metric_writers  metrics.jsonl, TensorBoard, stdout lines, write_json
  run_status      finished workdirs and the post-training hook

Nothing here imports `vgmae_jax.evals`: the tracking evaluation after
pretraining is the `after_training` callback `vgmae_jax.main` passes.
"""
