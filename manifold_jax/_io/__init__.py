"""Files: writing atomically (and keeping an interrupt from replacing a file), and the
g2o and TORO/iSAM pose-graph formats. Imports `_problems` and below."""
