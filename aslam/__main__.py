"""``python -m aslam ...`` is the ``aslam`` command."""

from aslam.cli import main

main()
