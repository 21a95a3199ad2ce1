"""What drives several stages: compare (with its history) and calibrate, the demo, the 2D
versus 3D benchmark. Workflows call the models, the comparison and the solvers, and hand their
results to the pure writers of ``tz3d.reports``; the command line (``tz3d.cli``) parses,
validates and calls a workflow. Nothing below this layer imports ``reports`` or ``cli``
(tests/test_architecture.py)."""
