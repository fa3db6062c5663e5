"""`python -m manifold_jax`: the command line, whose code and documentation are
`manifold_jax._cli` (the console script `manifold-jax` runs the same `run_program`)."""

from ._cli._main import main as main, run_program as run_program

if __name__ == "__main__":
    run_program()
