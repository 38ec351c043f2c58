"""``python -m aslam ...`` is the ``aslam`` command."""

from aslam.cli import main

if __name__ == "__main__":
  main()
