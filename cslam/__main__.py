"""`python -m cslam` runs the command line."""

from cslam.cli import main

main()
