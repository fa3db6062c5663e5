"""The command line, `python -m manifold_jax` (`_main.py` documents it). Imports
everything below it; nothing imports it but `__main__`."""
