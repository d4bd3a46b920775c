"""Device mesh and shardings for data-parallel training (jit + NamedSharding).

One 1-D mesh with a `'data'` axis spans every device of every process (after
`jax.distributed.initialize()` on multi-host jobs). Batches are sharded along
their leading axis over `'data'`; parameters and optimiser state are
replicated. The same code runs on 1 CPU, on N forced CPU devices
(`XLA_FLAGS=--xla_force_host_platform_device_count=N`) and on multi-host
GPU/TPU. FSDP can be added later by changing only `state_shardings`.
"""
import os
from typing import Any, Mapping, Sequence

import jax
import numpy as np

DATA_AXIS = 'data'


def make_mesh(devices: Sequence[jax.Device] | None = None) -> jax.sharding.Mesh:
  """Returns a 1-D `('data',)` mesh over `devices` (default: all, all hosts).

  Args:
    devices: the devices to use, e.g. `jax.devices()[:4]` for a sub-mesh in
      tests; None means `jax.devices()` (global, every process).

  Returns:
    A `jax.sharding.Mesh` with one axis named 'data' of size len(devices), with
    `AxisType.Auto` (shardings are propagated by XLA).
  """
  if devices is None:
    devices = jax.devices()
  devices = list(devices)
  if not devices:
    raise ValueError('make_mesh: devices must be non-empty, got []')
  if len(devices) == len(jax.devices()):
    # Let JAX pick a topology-aware ordering (rings on TPU).
    return jax.make_mesh((len(devices),), (DATA_AXIS,),
                         axis_types=(jax.sharding.AxisType.Auto,),
                         devices=devices)
  return jax.sharding.Mesh(np.asarray(devices), (DATA_AXIS,),
                           axis_types=(jax.sharding.AxisType.Auto,))


def replicated_sharding(mesh: jax.sharding.Mesh) -> jax.sharding.NamedSharding:
  """Sharding that keeps a full copy on every device of `mesh`."""
  return jax.sharding.NamedSharding(mesh, jax.sharding.PartitionSpec())


def data_sharding(mesh: jax.sharding.Mesh) -> jax.sharding.NamedSharding:
  """Sharding that splits the leading (batch) axis over 'data'."""
  return jax.sharding.NamedSharding(mesh, jax.sharding.PartitionSpec(DATA_AXIS))


def state_shardings(abstract_state: Any, mesh: jax.sharding.Mesh) -> Any:
  """Shardings for a (possibly abstract) train-state pytree: all replicated.

  Args:
    abstract_state: pytree of arrays or `jax.ShapeDtypeStruct`s.
    mesh: the mesh.

  Returns:
    A pytree of `NamedSharding`s with the structure of `abstract_state`.
  """
  rep = replicated_sharding(mesh)
  return jax.tree.map(lambda _: rep, abstract_state)


def replicate(value: Any, mesh: jax.sharding.Mesh) -> jax.Array:
  """A host value (same on every process) as a replicated global jax.Array.

  Works on multi-host meshes too (each process fills its own devices).
  """
  value = np.asarray(value)
  return jax.make_array_from_callback(value.shape, replicated_sharding(mesh),
                                      lambda index: value[index])


def local_batch_size(global_batch_size: int, mesh: jax.sharding.Mesh) -> int:
  """Per-process batch size for a global batch; checks divisibility.

  Raises:
    ValueError: if the global batch does not divide over the mesh devices.
  """
  num_devices = mesh.devices.size
  if global_batch_size % num_devices:
    raise ValueError(
        f'batch_size must be divisible by the number of devices '
        f'({num_devices}), got batch_size={global_batch_size}')
  local_devices = sum(
      1 for d in mesh.devices.flat if d.process_index == jax.process_index())
  return global_batch_size // num_devices * local_devices


def shard_batch(local_batch: Mapping[str, Any],
                mesh: jax.sharding.Mesh) -> dict[str, jax.Array]:
  """Builds global arrays from this process's slice of the batch.

  Args:
    local_batch: dict of numpy arrays, each [B_local, ...]; B_local is the
      global batch divided by `jax.process_count()`, and a multiple of the
      number of local devices in `mesh`.
    mesh: the mesh (global).

  Returns:
    Dict of `jax.Array`s with global shape [B_local * process_count, ...],
    sharded over 'data' along axis 0.
  """
  sharding = data_sharding(mesh)
  return {k: jax.make_array_from_process_local_data(sharding, np.asarray(v))
          for k, v in local_batch.items()}


def multihost_from_env(env: Mapping[str, str] | None = None) -> bool:
  """True when the environment describes a job with more than one process.

  Looks at `JAX_COORDINATOR_ADDRESS`, `SLURM_NTASKS` (e.g. '8' or '2(x4)'),
  `OMPI_COMM_WORLD_SIZE` and `TPU_WORKER_HOSTNAMES` (comma list). Used by
  `vgmae_jax.main --multihost=auto` to decide on
  `jax.distributed.initialize()`.
  """
  env = os.environ if env is None else env

  def count(name):
    try:
      return int(env.get(name, '1').split('(')[0])
    except ValueError:
      return 1
  tpu_hosts = [h for h in env.get('TPU_WORKER_HOSTNAMES', '').split(',') if h]
  return (bool(env.get('JAX_COORDINATOR_ADDRESS'))
          or count('SLURM_NTASKS') > 1 or count('OMPI_COMM_WORLD_SIZE') > 1
          or len(tpu_hosts) > 1)


def describe(mesh: jax.sharding.Mesh) -> str:
  """One-line description of the process/device layout (for logs)."""
  kinds = sorted({d.device_kind for d in mesh.devices.flat})
  return (f'process {jax.process_index()}/{jax.process_count()}, '
          f'{jax.local_device_count()} local / {mesh.devices.size} global '
          f'devices ({", ".join(kinds)}), mesh {dict(mesh.shape)}')
