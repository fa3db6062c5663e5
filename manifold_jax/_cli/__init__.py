"""The command line, `python -m manifold_jax`: `_main.py` (documented there) parses the
arguments and runs a command, `_fit_rotations.py` or `_demo.py`, each solving through
`_solve.py` and reporting through `_status.py`. Nothing imports this package but
`manifold_jax.__main__`."""
