"""The project's benchmarks: `python benchmarks/bench.py [--quick] [--json FILE]` is
`cslam bench` (see cslam/bench.py for what it measures)."""

import sys

from cslam.bench import main

sys.exit(main())
