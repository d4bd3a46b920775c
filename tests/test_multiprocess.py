"""Multi-process training for real: 2 processes x 2 CPU devices vs 1 x 4.

Every job goes through its launch script and so through `vgmae_jax.main`:
1 process is `launch/local_cpu.sh` (`--multihost=false`); 2 processes are
`launch/slurm_multihost.sh`, run unchanged with tests/fake_slurm/srun
first on PATH (it starts the tasks on this machine with the per-task SLURM
variables) and the job's SLURM variables set here. Each task then runs
`python -m vgmae_jax.main --multihost=true`, whose
`jax.distributed.initialize()` (no arguments) reads the coordinator
127.0.0.1:PORT (JAX_COORDINATOR_PORT, a free port), 2 processes and the
process id from SLURM's variables, as on a cluster (CPU collectives: gloo,
the jax 0.10 default, set explicitly). Each process has 2 CPU devices
(`--xla_force_host_platform_device_count=2`), so the mesh has 4 devices,
the same global batch (8 clips) as the 1 process x 4 devices job, and each
process feeds its own 4-clip slice (input_pipeline with
jax.process_index()/process_count()).

Round 1 (concurrently): A = 1 x 4 and B = 2 x 2, 4 steps from scratch,
checkpoints at steps 2 and 4, end-of-training eval. Round 2 (concurrently):
C = 1 x 4 resumed from B's step-2 checkpoint, trains steps 3-4; D = 2 x 2
restored from A's final (step-4) checkpoint, which only evaluates.
Checked: B's per-step losses equal A's; C's steps 3-4 equal B's (the
2-process run continuing in 2 processes) and A's; the eval metrics (loss,
masked and unmasked PSNR on 8 held-out clips, a function of the params)
of B, C and D equal A's; process 0 alone writes metrics; the log lines
show 2 processes and the resumed steps.

Tolerance: rtol 1e-5 on losses and eval metrics. The two layouts run the
same partitioned program on the same 4 per-device batches; only the
gradient all-reduce differs (in-process vs gloo across processes), i.e.
float32 summation order carried through 4 AdamW steps (measured: 7e-8).
Process 1 feeding process 0's slice instead of its own changes the losses
by up to 8e-2 relative (measured with that mutation), far outside it.

Run time is XLA's CPU compile (init, train step, eval: tens of CPU-seconds
each, per process). Two test-only settings cut it without touching the code
path: the XLA CPU backend at optimisation level 0 (same HLO, less LLVM
work), and a persistent compilation cache for the 1-process runs (C loads
A's executables instead of compiling). D restores at the end so that its
2 processes compile only the eval step, not the train step.
"""
import ctypes
import json
import os
import resource
import shutil
import signal
import socket
import subprocess
import sys
import time

import ml_collections
import numpy as np
import pytest

from configs import pretrain
from vgmae_jax.train import metric_writers

import tiny_configs

REPO = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
FAKE_SLURM = os.path.join(REPO, 'tests', 'fake_slurm')
STEPS = 4
RESUME_STEP = 2
RTOL = 1e-5
ROUND_TIMEOUT_S = 900  # per round; round 1 took 316-369 s (2 cores, load 4-8)
# Environment prefixes of cluster managers and JAX/XLA settings: dropped
# from the children's environment so that only what is set here applies.
_DROPPED_ENV = ('SLURM_', 'OMPI_', 'PMI_', 'PMIX_', 'TPU_', 'MEGASCALE_',
                'JAX_', 'XLA_', 'CUDA_VISIBLE_DEVICES')


def run_config() -> ml_collections.ConfigDict:
  """The tests' tiny config (tiny_configs) on a tiny in-memory dataset.

  16 synthetic train videos of 4 frames at 16x16 (generated in memory:
  data_dir ''), global batch 8, 4 steps, checkpoints every 2 steps.
  """
  config = tiny_configs.tiny_config(total_steps=STEPS,
                                    checkpoint_every=RESUME_STEP, log_every=1)
  with config.unlocked():
    config.data.synthetic_resolution = 16
    config.data.synthetic_num_frames = 4
    config.data.synthetic_num_train = 16
    config.data.synthetic_num_eval = 8
    config.data.data_dir = ''
  return config


def _flat(config, prefix=''):
  out = {}
  for key, value in config.items():
    if isinstance(value, ml_collections.ConfigDict):
      out.update(_flat(value, f'{prefix}{key}.'))
    else:
      out[prefix + key] = value
  return out


def config_flags() -> list[str]:
  """`--config.FIELD=VALUE` for every field where run_config() differs from
  configs/pretrain.py:tiny (so the CLI builds exactly run_config())."""
  base, want = _flat(pretrain.get_config('tiny')), _flat(run_config())
  assert set(base) == set(want)
  return [f'--config.{k}={v}' for k, v in sorted(want.items())
          if v != base[k]]


def free_port() -> int:
  """A TCP port that was free on 127.0.0.1 a moment ago."""
  with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
    s.bind(('127.0.0.1', 0))
    return s.getsockname()[1]


def child_env(local_devices: int, cache_dir: str, **extra: str
              ) -> dict[str, str]:
  """A clean environment: CPU only, `local_devices` forced host devices.

  `cache_dir` ('' = none) is JAX's persistent compilation cache. Only
  1-process runs get one: in a 2-process CPU job only process 0 writes the
  cache and process 1's keys differ, so process 0 would load the train step
  while process 1 still compiles it, and gloo's first collective on a
  device set fails unless every process joins within 30 s (a limit built
  into jaxlib 0.10).
  """
  env = {k: v for k, v in os.environ.items() if not k.startswith(_DROPPED_ENV)}
  env.update(
      XLA_FLAGS=(f'--xla_force_host_platform_device_count={local_devices} '
                 '--xla_backend_optimization_level=0 '
                 '--xla_llvm_disable_expensive_passes=true'),
      JAX_PLATFORMS='cpu', TF_CPP_MIN_LOG_LEVEL='3', PYTHONFAULTHANDLER='1',
      JAX_CPU_COLLECTIVES_IMPLEMENTATION='gloo',
      **extra)
  if cache_dir:
    env.update(JAX_COMPILATION_CACHE_DIR=cache_dir,
               JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS='0')
  return env


def _die_with_parent():
  """In the child before exec: SIGKILL it when the test process dies.

  Covers the launched script (and, through local_cpu.sh's exec, a 1-process
  job); the tasks of a 2-process job run on to their end.
  """
  try:
    ctypes.CDLL('libc.so.6', use_errno=True).prctl(1, signal.SIGKILL)
  except OSError:  # not Linux: the test's own cleanup still applies
    pass


class Run:
  """One training job, started through its launch script.

  1 process x 4 CPU devices: `bash launch/local_cpu.sh WORKDIR FLAGS` (it
  execs `python -m vgmae_jax.main ... --multihost=false`). 2 processes x 2
  CPU devices: `bash launch/slurm_multihost.sh WORKDIR FLAGS`, unchanged,
  with tests/fake_slurm first on PATH (its `srun` starts the 2 tasks on this
  machine) and the variables SLURM gives the job: SLURM_JOB_ID,
  SLURM_STEP_NODELIST=127.0.0.1, SLURM_NTASKS=2, SLURM_GPUS_ON_NODE=2, plus
  JAX_COORDINATOR_PORT (a free port; otherwise JAX derives it from the job
  id).

  Attributes:
    name: label ('1x4', '2x2', ...).
    workdir: the run's --workdir.
    num_processes: 1 or 2.
    proc: the `subprocess.Popen` of the script (its own session).
    logs: stdout+stderr of JAX process i at index i; for 2 processes the
      script's own output is logs[2].
  """

  def __init__(self, name: str, workdir: str, num_processes: int,
               log_dir: str, cache_dir: str):
    """Starts the job.

    Args:
      name: the label.
      workdir: --workdir of the run.
      num_processes: 1 (4 CPU devices) or 2 (2 CPU devices each).
      log_dir: where the logs go (`<name>.p<i>.log`).
      cache_dir: the persistent compilation cache, used by 1-process runs
        only (see `child_env`).
    """
    self.name, self.workdir, self.num_processes = name, workdir, num_processes
    self.logs = [os.path.join(log_dir, f'{name}.p{i}.log')
                 for i in range(num_processes)]
    if num_processes == 1:
      script, env = 'local_cpu.sh', child_env(4, cache_dir)
      out = self.logs[0]
    else:
      script, task_dir = 'slurm_multihost.sh', os.path.join(log_dir, name)
      os.makedirs(task_dir)
      self.logs = [os.path.join(task_dir, f'task{i}.log')
                   for i in range(num_processes)]
      out = os.path.join(log_dir, f'{name}.script.log')
      self.logs.append(out)
      port = free_port()
      env = child_env(
          2, '', PATH=os.pathsep.join([FAKE_SLURM, os.environ['PATH']]),
          REPO=REPO, CONFIG='configs/pretrain.py:tiny',
          SLURM_JOB_ID=str(port), SLURM_STEP_NODELIST='127.0.0.1',
          SLURM_NTASKS=str(num_processes), SLURM_GPUS_ON_NODE='2',
          JAX_COORDINATOR_PORT=str(port), FAKE_SRUN_LOG_DIR=task_dir)
    env['PYTHON'] = sys.executable
    with open(out, 'w') as f:
      self.proc = subprocess.Popen(
          ['bash', os.path.join(REPO, 'launch', script), workdir,
           *config_flags()],
          cwd=REPO, stdout=f, stderr=subprocess.STDOUT, env=env,
          start_new_session=True, preexec_fn=_die_with_parent)

  def log_text(self, i: int) -> str:
    with open(self.logs[i], errors='replace') as f:
      return f.read()

  def report(self) -> str:
    """The exit code and the tail of every log (for failures)."""
    parts = [f'=== {self.name}: exit {self.proc.returncode}']
    for i, log in enumerate(self.logs):
      tail = '\n'.join(self.log_text(i).splitlines()[-40:])
      parts.append(f'--- {log}:\n{tail}')
    return '\n'.join(parts)

  def kill(self):
    """SIGABRT to the job's process group (faulthandler prints every
    Python thread's stack into the logs), then SIGKILL."""
    if self.proc.poll() is not None:
      return
    for sig in (signal.SIGABRT, signal.SIGKILL):
      try:
        os.killpg(self.proc.pid, sig)
      except ProcessLookupError:
        return
      try:
        self.proc.wait(timeout=10)
        return
      except subprocess.TimeoutExpired:
        pass


def _children_cpu_s() -> float:
  """CPU seconds (user + system) of the finished, waited-for children."""
  usage = resource.getrusage(resource.RUSAGE_CHILDREN)
  return usage.ru_utime + usage.ru_stime


def wait_all(runs: list[Run], timeout_s: float) -> None:
  """Waits for every process; fails fast (killing the rest) on an error.

  A crashed process would leave its peer blocked in a collective, so a
  non-zero exit anywhere, or the timeout, kills all processes and fails the
  test with every log tail. Prints the round's wall and CPU seconds.
  """
  start, cpu = time.monotonic(), _children_cpu_s()
  deadline = start + timeout_s
  while any(r.proc.poll() is None for r in runs):
    failed = any(r.proc.returncode not in (None, 0) for r in runs)
    if failed or time.monotonic() > deadline:
      for run in runs:
        run.kill()
      why = 'a job failed' if failed else f'timeout after {timeout_s} s'
      pytest.fail(f'{why}:\n' + '\n'.join(r.report() for r in runs))
    time.sleep(0.5)
  if any(r.proc.returncode for r in runs):
    pytest.fail('a job failed:\n' + '\n'.join(r.report() for r in runs))
  print(f"{' + '.join(r.name for r in runs)}: "
        f'{time.monotonic() - start:.0f} s wall, '
        f'{_children_cpu_s() - cpu:.0f} CPU-s')


def losses(workdir: str) -> dict[int, float]:
  """{step: training loss} from the run's metrics.jsonl."""
  rows = metric_writers.read_jsonl(os.path.join(workdir, 'metrics.jsonl'))
  train_rows = [r for r in rows if 'loss' in r]
  steps = [r['step'] for r in train_rows]
  assert len(steps) == len(set(steps)), f'duplicate rows (2 writers?) {steps}'
  return {r['step']: r['loss'] for r in train_rows}


def eval_metrics(workdir: str) -> dict[str, float]:
  """The 'eval/...' entries of final_metrics.json (written at step 4)."""
  with open(os.path.join(workdir, 'final_metrics.json')) as f:
    final = json.load(f)
  assert final['step'] == STEPS, final
  return {k: v for k, v in final.items() if k.startswith('eval/')}


def copy_checkpoint(src_workdir: str, dst_workdir: str, step: int) -> None:
  """Puts only checkpoint `step` of src into a fresh workdir."""
  shutil.copytree(os.path.join(src_workdir, 'checkpoints', str(step)),
                  os.path.join(dst_workdir, 'checkpoints', str(step)))


def assert_close(got: dict, want: dict, what: str) -> None:
  assert sorted(got) == sorted(want), (what, sorted(got), sorted(want))
  keys = sorted(want)
  a, b = (np.asarray([d[k] for k in keys], np.float64) for d in (got, want))
  print(f'{what}: max relative difference '
        f'{np.max(np.abs(a - b) / np.maximum(np.abs(b), 1e-30)):.1e}')
  np.testing.assert_allclose(a, b, rtol=RTOL, err_msg=f'{what}: {keys}')


@pytest.mark.slow
def test_two_processes_match_one_and_checkpoints_cross(tmp_path):
  """2 x 2 devices == 1 x 4 per step; checkpoints cross both ways."""
  log_dir, cache = str(tmp_path / 'logs'), str(tmp_path / 'jax_cache')
  os.makedirs(log_dir)
  wd = {k: str(tmp_path / k) for k in ('1x4', '2x2', '2x2_to_1x4',
                                       '1x4_to_2x2')}
  runs = []

  def start(name, num_processes):
    runs.append(Run(name, wd[name], num_processes, log_dir, cache))
    return runs[-1]

  try:
    # Round 1: from scratch, 1 process x 4 devices next to 2 x 2.
    two = start('2x2', 2)
    start('1x4', 1)
    wait_all(runs, ROUND_TIMEOUT_S)
    for i in range(2):  # the script's JAX_LOCAL_DEVICE_IDS reached JAX
      text = two.log_text(i)
      assert f'JAX process {i}/2, 2 local / 4 global devices' in text and (
          'initialized with visible devices: 0,1' in text), two.report()
    ref = losses(wd['1x4'])
    assert sorted(ref) == list(range(1, STEPS + 1)) and all(
        np.isfinite(list(ref.values())))
    assert_close(losses(wd['2x2']), ref, '2 processes vs 1, losses')
    ref_eval = eval_metrics(wd['1x4'])
    assert {'eval/loss', 'eval/psnr', 'eval/psnr_full'} <= set(ref_eval)
    assert_close(eval_metrics(wd['2x2']), ref_eval, '2 vs 1 processes, eval')
    meta = os.path.join(wd['2x2'], 'checkpoints', str(RESUME_STEP), 'meta',
                        'metadata')
    with open(meta) as f:
      assert json.load(f)['metadata']['process_count'] == 2

    # Round 2: 1 process resumes the 2-process run at step 2 and trains on;
    # 2 processes restore the 1-process run's final state and evaluate it.
    copy_checkpoint(wd['2x2'], wd['2x2_to_1x4'], RESUME_STEP)
    copy_checkpoint(wd['1x4'], wd['1x4_to_2x2'], STEPS)
    runs.clear()
    to_two, to_one = start('1x4_to_2x2', 2), start('2x2_to_1x4', 1)
    wait_all(runs, ROUND_TIMEOUT_S)
    for run, step in ((to_one, RESUME_STEP), (to_two, STEPS)):
      ckpts = os.path.join(run.workdir, 'checkpoints')
      assert f'resumed from {ckpts} at step {step}' in run.log_text(0), (
          run.report())
    two_later = {s: v for s, v in losses(wd['2x2']).items() if s > RESUME_STEP}
    assert_close(losses(wd['2x2_to_1x4']), two_later,
                 '2-process checkpoint resumed in 1 process vs continued in 2')
    assert_close(losses(wd['2x2_to_1x4']),
                 {s: v for s, v in ref.items() if s > RESUME_STEP},
                 '2 -> 1 process vs 1 process throughout')
    assert not losses(wd['1x4_to_2x2'])  # restored at the end: no steps
    for name in ('2x2_to_1x4', '1x4_to_2x2'):
      assert_close(eval_metrics(wd[name]), ref_eval, f'{name}: eval')
  finally:
    for run in runs:
      run.kill()
