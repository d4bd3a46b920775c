"""A dead peer: 2 processes on 127.0.0.1, one killed, then the rerun.

The processes are started as srun would start them under SLURM (per-process
SLURM_PROCID / SLURM_NODEID / SLURM_LOCALID, the job's SLURM_NTASKS=2 and
SLURM_STEP_NODELIST=127.0.0.1, JAX_COORDINATOR_PORT, JAX_LOCAL_DEVICE_IDS;
2 CPU devices each, gloo collectives: tests/test_multiprocess.py), each
running `python -m vgmae_jax.main --multihost=true` (through
tests/peer_faults.py, which can inject one fault) with the tiny in-memory
config of test_multiprocess, 8 steps, checkpoints every 2 steps and
config.peer_timeout_s = PEER_TIMEOUT_S.

  1. Process 0 (the coordinator) SIGKILLs itself during the save of step
     4, after orbax committed it and before its digest record: process 1
     must exit 75 within the bound with one line naming process 0 and the
     newest verified checkpoint (step 2); step 4 stays on disk with its
     commit markers.
  2. The same command again: step 4 (no record) is set aside in one line,
     the run resumes from step 2 and its steps 3 and 4 give the losses job 1
     logged, bit for bit (same state, data position and RNG: the rerun is
     exact). Then process 1 is SIGKILLed mid-run (after step 5 is logged
     and step 4's new record is written):
     process 0 must exit 75 within the bound with one line naming process 1
     and step 4 (saved again, verified this time).

Run time is XLA's CPU compile (init and train step; neither job reaches the
final eval) in each process of the 2 jobs, at test_multiprocess's
optimisation level 0.
"""
import json
import os
import re
import resource
import signal
import subprocess
import sys
import time

import pytest

import test_multiprocess

REPO = test_multiprocess.REPO
STEPS, EVERY = 8, 2
PEER_TIMEOUT_S = 10
# The stated bound is peer_timeout_s + one heartbeat interval (1 s here);
# the margin is for a loaded 2-core machine.
EXIT_BOUND_S = PEER_TIMEOUT_S + 1 + 25
JOB_TIMEOUT_S = 900
LOST = 75


def job_flags() -> list[str]:
  flags = [f for f in test_multiprocess.config_flags()
           if not f.startswith(('--config.total_steps=',
                                '--config.checkpoint_every='))]
  return flags + [f'--config.total_steps={STEPS}',
                  f'--config.checkpoint_every={EVERY}',
                  f'--config.peer_timeout_s={PEER_TIMEOUT_S}']


def start_job(workdir: str, log_dir: str, name: str,
              **fault: str) -> list[subprocess.Popen]:
  """The two processes of one job; logs in `<log_dir>/<name>.p<i>.log`."""
  port = test_multiprocess.free_port()
  procs = []
  for i in range(2):
    env = test_multiprocess.child_env(
        2, '', SLURM_JOB_ID=str(port), SLURM_STEP_NODELIST='127.0.0.1',
        SLURM_NTASKS='2', SLURM_PROCID=str(i), SLURM_NODEID=str(i),
        SLURM_LOCALID='0', JAX_COORDINATOR_PORT=str(port),
        JAX_LOCAL_DEVICE_IDS='0,1',
        PYTHONPATH=REPO, **fault)
    with open(os.path.join(log_dir, f'{name}.p{i}.log'), 'w') as log:
      procs.append(subprocess.Popen(
          [sys.executable, os.path.join(REPO, 'tests', 'peer_faults.py'),
           '--config=configs/pretrain.py:tiny', f'--workdir={workdir}',
           '--multihost=true', *job_flags()],
          cwd=REPO, env=env, stdout=log, stderr=subprocess.STDOUT,
          start_new_session=True))
  return procs


def log_text(log_dir: str, name: str, i: int) -> str:
  with open(os.path.join(log_dir, f'{name}.p{i}.log'), errors='replace') as f:
    return f.read()


def losses(workdir: str) -> dict[int, float]:
  path = os.path.join(workdir, 'metrics.jsonl')
  if not os.path.exists(path):
    return {}
  with open(path) as f:
    rows = [json.loads(line) for line in f if line.strip()]
  return {r['step']: r['loss'] for r in rows if 'loss' in r}


def kill_all(procs: list[subprocess.Popen]) -> None:
  for proc in procs:
    if proc.poll() is None:
      os.killpg(proc.pid, signal.SIGKILL)
      proc.wait()


def lost_line(text: str) -> str:
  """The one 'error: lost JAX process' line of a log (asserts one)."""
  lines = [l for l in text.splitlines() if 'lost JAX process' in l]
  assert len(lines) == 1, lines
  return lines[0]


def survivor_exit(proc: subprocess.Popen, since: float, what: str) -> int:
  """The survivor's exit code; asserts it came within EXIT_BOUND_S."""
  rc = proc.wait(timeout=EXIT_BOUND_S + 60)
  took = time.monotonic() - since
  print(f'{what}: the survivor exited {rc} {took:.1f} s later')
  assert took <= EXIT_BOUND_S, took
  return rc


@pytest.mark.slow
def test_a_dead_peer_stops_the_survivor_and_the_rerun_is_exact(tmp_path):
  """Would catch: a survivor that hangs, crashes without the project's line
  or with exit 0; a line that names the wrong process or checkpoint; a
  rerun that uses the save the death interrupted (step 4 without its
  record), or resumes inexactly."""
  workdir, log_dir = str(tmp_path / 'run'), str(tmp_path / 'logs')
  os.makedirs(log_dir)
  ckpts = os.path.join(workdir, 'checkpoints')
  rerun = 'rerun all processes with the same command to resume from it'
  procs = []
  started = time.monotonic()
  try:
    # 1. Process 0 dies during the save of step 4 (committed, no record).
    procs = start_job(workdir, log_dir, 'one',
                      VGMAE_TEST_DIE_BEFORE_RECORD='0:4')
    assert procs[0].wait(timeout=JOB_TIMEOUT_S) == -signal.SIGKILL, (
        log_text(log_dir, 'one', 0)[-3000:])
    assert survivor_exit(procs[1], time.monotonic(),
                         'job 1, process 0 killed') == LOST, (
        log_text(log_dir, 'one', 1)[-4000:])
    line = lost_line(log_text(log_dir, 'one', 1))
    print(line)
    assert line.startswith('error: lost JAX process 0 of 2 ('), line
    assert line.endswith(f'stopping process 1 (exit 75); the newest verified '
                         f'checkpoint is step 2 in {ckpts}: {rerun}'), line
    assert os.path.isfile(os.path.join(ckpts, '4', 'commit_success.txt'))
    assert not os.path.exists(os.path.join(ckpts, '4', 'digests.json'))
    # Step 4's save is asynchronous: under load the next steps may run (and
    # be logged) before process 0 dies at the record; none after it counts.
    first = losses(workdir)
    assert sorted(first)[:4] == [1, 2, 3, 4], first

    # 2. The rerun sets step 4 aside and resumes exactly from step 2; then
    # process 1 is SIGKILLed mid-run.
    procs = start_job(workdir, log_dir, 'two')
    deadline = time.monotonic() + JOB_TIMEOUT_S
    recorded = os.path.join(ckpts, '4', 'digests.json')
    while max(losses(workdir), default=0) < 5 or not os.path.exists(recorded):
      assert all(p.poll() is None for p in procs), log_text(log_dir, 'two', 0)
      assert time.monotonic() < deadline, 'job 2 did not reach step 5'
      time.sleep(0.2)
    os.kill(procs[1].pid, signal.SIGKILL)
    assert survivor_exit(procs[0], time.monotonic(),
                         'job 2, process 1 killed') == LOST, (
        log_text(log_dir, 'two', 0)[-4000:])
    text = log_text(log_dir, 'two', 0)
    assert (f'Using checkpoint step 2 in {ckpts}: step 4 failed its '
            'integrity check (digests.json: missing (the save did not '
            f"finish)), moved to {os.path.join(ckpts, 'unverified', '4')} "
            '(not deleted).') in text
    assert f'resumed from {ckpts} at step 2' in text
    second = losses(workdir)
    assert second[3] == first[3] and second[4] == first[4], (first, second)
    line = lost_line(text)
    print(line)
    assert re.fullmatch(
        r'error: lost JAX process 1 of 2 \(no heartbeat for \d+ s'
        r"(; JAX's distributed runtime aborted)?\): "
        rf'stopping process 0 \(exit 75\); the newest verified checkpoint '
        rf'is step 4 in {re.escape(ckpts)}: {rerun}', line), line
  finally:
    kill_all(procs)
    usage = resource.getrusage(resource.RUSAGE_CHILDREN)
    print(f'2 jobs: {time.monotonic() - started:.0f} s wall, '
          f'{usage.ru_utime + usage.ru_stime:.0f} CPU-s')
