"""`python -m vgmae_jax.evaluate`: the TAP-Vid evaluator (evals/evaluator)."""
from vgmae_jax.evals.evaluator import run

if __name__ == '__main__':
  run()
