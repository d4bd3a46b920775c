r"""Training-step benchmark: tiny speed on the local devices, base/large sizing.

  .venv/bin/python -m benchmarks.bench_train                  # all parts, as
                                                # the configs set them
  .venv/bin/python -m benchmarks.bench_train --parts=tiny --steps=10
  .venv/bin/python -m benchmarks.bench_train --parts=base,large --json=out.json
  .venv/bin/python -m benchmarks.bench_train --parts=base --no_stub \
      --attention=xla,blockwise --remat=none,full,save_dots --batch_sizes=1,2
  .venv/bin/python -m benchmarks.bench_train --parts=base,large --no_stub \
      --attention=blockwise --remat=full --scan_layers=decoder --fast_compile
  .venv/bin/python -m benchmarks.bench_train --parts=tiny_choices \
      --tiny_choices=xla:none,auto:none

Parts:
  tiny         steps/s and clips/s of the jitted train step (configs/pretrain.py
               :tiny, its global batch on every local device), after compiling;
               the renderer's share of the step measured two ways: (a) the same
               step with `render_video` replaced by a trivial stand-in
               (share = 1 - t_stub / t_full), (b) the renderer alone, forward +
               backward on the model's own initial Gaussians for one batch.
  tiny_choices the tiny step time for each attention:remat pair, one run.
  base, large  per attention x remat x batch size (one device, params never
               allocated: eval_shape + lower with ShapeDtypeStructs) the
               compiled train-step FLOPs from XLA's cost analysis, with and
               without the renderer, and the memory the compiled step needs on
               the device (memory_analysis: arguments + outputs + temporaries,
               minus donated aliases). Without --attention, --remat and
               --scan_layers each config's own model.attention, model.remat
               and model.scan_layers are measured (base: full remat and a
               scanned decoder); the flags name others to compare;
               --fast_compile compiles with FAST_CPU_COMPILE (LLVM options;
               measured on base blockwise/full before scan_layers: 3.198 GB
               of temporaries against 3.207 GB at the default options, in
               166 s instead of 762 s).
Caveat: XLA's cost analysis counts the body of a while loop once, so the
tiled renderer's FLOPs are a lower bound; the network FLOPs (renderer
stubbed) are exact. Memory figures come from the backend that compiles (CPU
here); a GPU compile of the same program gives similar, not equal, numbers.
"""
import argparse
import contextlib
import functools
import itertools
import json
import os
import time

import jax
import jax.numpy as jnp
import numpy as np

from configs import pretrain
from vgmae_jax import models
from vgmae_jax.models import vgmae
from vgmae_jax.train import losses
from vgmae_jax.train import sharding
from vgmae_jax.train import train_state
from vgmae_jax.train import trainer


# Per-compile XLA options that roughly halve a CPU compile of a train step
# (LLVM at -O0; the program computes the same function, more slowly). For
# tests and tiny checks whose time is compile-bound:
# `jitted.lower(...).compile(FAST_CPU_COMPILE)`. Never for timings on GPU.
FAST_CPU_COMPILE = {'xla_backend_optimization_level': 0,
                    'xla_llvm_disable_expensive_passes': True}


def _stub_render_video(gaussians, camera, background, **unused):
  """Trivial stand-in: each frame = opacity-weighted mean colour, flat."""
  del unused
  b, t = gaussians['colors'].shape[:2]
  w = gaussians['opacities'][:, None, :, None]                   # [B,1,N,1]
  a = jnp.mean(gaussians['opacities'], -1)[:, None, None]        # [B,1,1]
  color = jnp.sum(w * gaussians['colors'], 2) / jnp.maximum(
      jnp.sum(w, 2), 1e-6)                                        # [B,T,3]
  color = a * color + (1 - a) * background
  h, wd = camera.height, camera.width
  image = jnp.broadcast_to(color[:, :, None, None, :], (b, t, h, wd, 3))
  alpha = jnp.broadcast_to(a[..., 0][..., None, None], (b, t, h, wd))
  return {'image': image, 'alpha': alpha}


@contextlib.contextmanager
def stub_renderer():
  real = vgmae.render_video
  vgmae.render_video = _stub_render_video
  try:
    yield
  finally:
    vgmae.render_video = real


def _step_fn(config, mesh, state_shardings=None):
  model = models.create_model(config.model_name, config.model)
  tx, lr_fn = train_state.create_optimizer(config)
  abstract = train_state.abstract_train_state(config, mesh, model=model, tx=tx)
  shardings = state_shardings or jax.tree.map(lambda x: x.sharding, abstract)
  step_fn, _ = trainer.jit_steps(model, losses.LOSSES[config.model_name],
                                 lr_fn, shardings, mesh)
  return model, tx, abstract, step_fn


def _time_steps(config, mesh, batch, steps):
  model, tx, _, step_fn = _step_fn(config, mesh)
  state = train_state.create_train_state(config, jax.random.PRNGKey(0), mesh,
                                         model=model, tx=tx)
  gbatch = sharding.shard_batch(batch, mesh)
  t0 = time.perf_counter()
  state, metrics = step_fn(state, gbatch)
  jax.block_until_ready(metrics)
  compile_s = time.perf_counter() - t0
  times, cpu = [], []
  for _ in range(steps):
    t0, c0 = time.perf_counter(), time.process_time()
    state, metrics = step_fn(state, gbatch)
    jax.block_until_ready(metrics)
    times.append(time.perf_counter() - t0)
    cpu.append(time.process_time() - c0)
  return compile_s, float(np.median(times)), float(np.median(cpu)), state, model


def render_video_fwd_bwd(model_config):
  """Jitted renderer forward + backward of a batch of the model's Gaussians
  (value and gradient of sum(images)), with the model's camera and options."""
  camera = vgmae.make_camera(model_config)
  background = vgmae.background_color()
  opts = vgmae.render_options(model_config)

  @jax.jit
  def render_fwd_bwd(g):
    def f(g):
      return jnp.sum(vgmae.render_video(g, camera, background, **opts)['image'])
    return jax.value_and_grad(f)(g)

  return render_fwd_bwd


def bench_tiny(steps: int) -> dict:
  config = pretrain.get_config('tiny')
  mesh = sharding.make_mesh(jax.local_devices())
  m = config.model
  rng = np.random.default_rng(0)
  # Smooth random clips (the speed does not depend on the content much; the
  # renderer's does through tile occupancy, which comes from the model).
  batch = {'video': rng.random((config.batch_size, m.num_frames, m.image_size,
                                m.image_size, 3), dtype=np.float32)}
  compile_s, t_full, cpu_full, state, model = _time_steps(config, mesh, batch,
                                                         steps)
  with stub_renderer():
    _, t_stub, cpu_stub, _, _ = _time_steps(config, mesh, batch, steps)

  # Renderer alone (fwd + bwd) on the model's own Gaussians for this batch.
  _, aux = jax.jit(functools.partial(model.apply, train=False))(
      {'params': state.params}, batch['video'],
      rngs={'masking': jax.random.PRNGKey(1)})
  gaussians = jax.device_get(aux['gaussians'])
  render_fwd_bwd = render_video_fwd_bwd(m)
  jax.block_until_ready(render_fwd_bwd(gaussians))
  times, cpu = [], []
  for _ in range(steps):
    t0, c0 = time.perf_counter(), time.process_time()
    jax.block_until_ready(render_fwd_bwd(gaussians))
    times.append(time.perf_counter() - t0)
    cpu.append(time.process_time() - c0)
  t_render, cpu_render = float(np.median(times)), float(np.median(cpu))
  return {
      'config': 'tiny', 'devices': f'{mesh.devices.size} x '
                                   f'{jax.devices()[0].device_kind}',
      'batch_size': config.batch_size,
      'video': [m.num_frames, m.image_size, m.image_size],
      'num_gaussians': m.num_gaussians, 'compile_s': compile_s,
      'step_s': t_full, 'steps_per_s': 1 / t_full,
      'clips_per_s': config.batch_size / t_full,
      'step_s_renderer_stubbed': t_stub,
      'renderer_share_by_stub': 1 - t_stub / t_full,
      'renderer_fwd_bwd_s': t_render,
      'renderer_share_direct': t_render / t_full,
      # CPU seconds used by this process (all threads): steadier than wall
      # time when other jobs share the cores.
      'step_cpu_s': cpu_full, 'step_cpu_s_renderer_stubbed': cpu_stub,
      'renderer_fwd_bwd_cpu_s': cpu_render,
      'renderer_share_by_stub_cpu': 1 - cpu_stub / cpu_full,
      'renderer_share_direct_cpu': cpu_render / cpu_full,
      'load_average_1min': os.getloadavg()[0], 'cpu_count': os.cpu_count(),
  }


def _memory(compiled) -> dict:
  mem = compiled.memory_analysis()
  if mem is None:
    return {}
  out = {k: int(getattr(mem, k)) for k in (
      'argument_size_in_bytes', 'output_size_in_bytes',
      'temp_size_in_bytes', 'alias_size_in_bytes',
      'generated_code_size_in_bytes') if hasattr(mem, k)}
  out['peak_estimate_bytes'] = (
      out.get('argument_size_in_bytes', 0) + out.get('output_size_in_bytes', 0)
      + out.get('temp_size_in_bytes', 0) - out.get('alias_size_in_bytes', 0))
  return out


def _flops(compiled) -> float:
  cost = compiled.cost_analysis()
  if isinstance(cost, (list, tuple)):
    cost = cost[0]
  return float(cost.get('flops', float('nan')))


def size_config(variant: str, *, attention: str | None = None,
                remat: str | None = None, scan_layers: str | None = None,
                batch_size: int = 1, model_overrides=None):
  """`configs/pretrain.py:<variant>` at `batch_size` clips, with the given
  model.attention / remat / scan_layers (None keeps the variant's own) and
  further config.model fields (`model_overrides`, e.g. num_gaussians)."""
  config = pretrain.get_config(variant)
  with config.unlocked():
    config.batch_size = batch_size
    for field, value in (('attention', attention), ('remat', remat),
                         ('scan_layers', scan_layers)):
      if value is not None:
        config.model[field] = value
    config.model.update(dict(model_overrides or {}))
  return config


def bench_size(variant: str, attention: str | None = None,
               remat: str | None = None, batch_size: int = 1,
               stub: bool = True, scan_layers: str | None = None,
               fast_compile: bool = False, full: bool = True,
               model_overrides=None) -> dict:
  """Compiled FLOPs and memory of one train step of `variant` at
  `batch_size` clips on one device, with the given model.attention,
  model.remat and model.scan_layers (None = the variant's own, as
  `configs/pretrain.py` sets them; no allocation). `stub` adds the
  renderer-stubbed compile, `full=False` drops the one with the renderer
  (at least one of the two); `fast_compile` uses FAST_CPU_COMPILE;
  `model_overrides` ({field: value}) sets further config.model fields
  (e.g. num_gaussians)."""
  if not (stub or full):
    raise ValueError('bench_size: stub and full are both False: nothing to '
                     'compile')
  config = size_config(variant, attention=attention, remat=remat,
                       scan_layers=scan_layers, batch_size=batch_size,
                       model_overrides=model_overrides)
  attention, remat = config.model.attention, config.model.remat
  scan_layers = config.model.scan_layers
  mesh = sharding.make_mesh(jax.local_devices()[:1])
  m = config.model
  batch = {'video': jax.ShapeDtypeStruct(
      (batch_size, m.num_frames, m.image_size, m.image_size, 3), jnp.float32,
      sharding=sharding.data_sharding(mesh))}
  result = {'config': variant, 'attention': attention, 'remat': remat,
            'scan_layers': scan_layers, 'fast_compile': fast_compile,
            'batch_size': batch_size,
            'video': [m.num_frames, m.image_size, m.image_size],
            'num_gaussians': m.num_gaussians, 'mask_ratio': m.mask_ratio}
  variants = [('', contextlib.nullcontext())] if full else []
  if stub:
    variants.append(('_renderer_stubbed', stub_renderer()))
  for label, ctx in variants:
    with ctx:
      _, _, abstract, step_fn = _step_fn(config, mesh)
      t0 = time.perf_counter()
      compiled = step_fn.lower(abstract, batch).compile(
          FAST_CPU_COMPILE if fast_compile else None)
      result[f'compile_s{label}'] = time.perf_counter() - t0
      result[f'train_flops{label}'] = _flops(compiled)
      result[f'train_flops_per_clip{label}'] = _flops(compiled) / batch_size
      result[f'memory{label}'] = _memory(compiled)
      result[f'temp_bytes_per_clip{label}'] = result[f'memory{label}'].get(
          'temp_size_in_bytes', 0) / batch_size
  result['num_params'] = int(sum(
      np.prod(x.shape) for x in jax.tree.leaves(abstract.params)))
  result['state_bytes'] = int(sum(
      np.prod(x.shape) * x.dtype.itemsize for x in jax.tree.leaves(abstract)))
  return result


def bench_tiny_choices(steps: int, choices) -> list[dict]:
  """Tiny train-step time for each (attention, remat), side by side."""
  out = []
  for attention, remat in choices:
    config = pretrain.get_config('tiny')
    with config.unlocked():
      config.model.attention = attention
      config.model.remat = remat
    mesh = sharding.make_mesh(jax.local_devices())
    m = config.model
    batch = {'video': np.random.default_rng(0).random(
        (config.batch_size, m.num_frames, m.image_size, m.image_size, 3),
        dtype=np.float32)}
    compile_s, t, cpu, _, _ = _time_steps(config, mesh, batch, steps)
    out.append({'config': 'tiny', 'attention': attention, 'remat': remat,
                'batch_size': config.batch_size, 'compile_s': compile_s,
                'step_s': t, 'step_cpu_s': cpu})
  return out


def format_table(records: list[dict]) -> str:
  """A markdown table of bench_size records."""
  lines = ['| config | attention | remat | scan_layers | batch '
           '| temporaries / clip (GB) | whole step (GB) | train state (GB) '
           '| TFLOP / clip |',
           '|---|---|---|---|---|---|---|---|---|']
  for r in records:
    sfx = '' if 'memory' in r else '_renderer_stubbed'   # --stub_only
    mem = r['memory' + sfx]
    name = r['config'] + (' (renderer stubbed)' if sfx else '')
    lines.append(
        f"| {name} | {r['attention']} | {r['remat']} | "
        f"{r.get('scan_layers', 'none')} | {r['batch_size']} | "
        f"{r['temp_bytes_per_clip' + sfx] / 1e9:.2f} | "
        f"{mem.get('peak_estimate_bytes', 0) / 1e9:.2f} | "
        f"{r['state_bytes'] / 1e9:.2f} | "
        f"{r['train_flops_per_clip' + sfx] / 1e12:.3f} |")
  return '\n'.join(lines)


def _choices(flag: str) -> list[str | None]:
  """'a,b' -> ['a', 'b']; '' -> [None] (the config's own value)."""
  return [v for v in flag.split(',') if v] or [None]


def main():
  parser = argparse.ArgumentParser(description=__doc__.split('\n')[0])
  parser.add_argument('--parts', default='tiny,base,large')
  parser.add_argument('--steps', type=int, default=5)
  for field, values in (('attention', 'xla,blockwise,...'),
                        ('remat', 'none,full,save_dots'),
                        ('scan_layers', 'none,decoder,all')):
    parser.add_argument(f'--{field}', default='',
                        help=f'comma list for base/large ({values}); '
                             f"'' = each config's own model.{field}")
  parser.add_argument('--batch_sizes', default='1',
                      help='comma list of clips per step for base/large')
  parser.add_argument('--fast_compile', action='store_true',
                      help='base/large: compile with FAST_CPU_COMPILE '
                           '(memory within 0.3%%, ~4x faster compile)')
  parser.add_argument('--no_stub', action='store_true',
                      help='skip the renderer-stubbed compile of base/large')
  parser.add_argument('--stub_only', action='store_true',
                      help='base/large: only the renderer-stubbed compile '
                           '(the exact network FLOPs, e.g. per remat policy)')
  parser.add_argument('--tiny_choices', default='',
                      help="e.g. 'xla:none,auto:none': tiny step time per "
                           'choice, side by side (part tiny_choices)')
  parser.add_argument('--json', default='')
  args = parser.parse_args()
  results = []

  def emit(res):
    print(json.dumps(res, indent=1), flush=True)
    results.append(res)
    if args.json:   # rewritten after every record: a long run keeps them
      with open(args.json, 'w') as f:
        json.dump(results, f, indent=1)

  for part in args.parts.split(','):
    t0 = time.perf_counter()
    if part == 'tiny':
      emit(dict(bench_tiny(args.steps), bench_wall_s=0.))
    elif part == 'tiny_choices':
      choices = [c.split(':') for c in args.tiny_choices.split(',')]
      for res in bench_tiny_choices(args.steps, choices):
        emit(res)
    else:
      for batch_size in (int(b) for b in args.batch_sizes.split(',')):
        for attention, remat, scan_layers in itertools.product(
            _choices(args.attention), _choices(args.remat),
            _choices(args.scan_layers)):
          t0 = time.perf_counter()
          res = bench_size(part, attention, remat, batch_size,
                           stub=not args.no_stub, scan_layers=scan_layers,
                           fast_compile=args.fast_compile,
                           full=not args.stub_only)
          res['bench_wall_s'] = time.perf_counter() - t0
          emit(res)
  sized = [r for r in results
           if 'memory' in r or 'memory_renderer_stubbed' in r]
  if sized:
    print(format_table(sized))


if __name__ == '__main__':
  main()
