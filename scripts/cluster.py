#!/usr/bin/env python3
"""Start N ``silica serve`` replicas and a real nginx in front of them, on loopback, without Docker.

The command line of :mod:`silica_harness.cluster` (the machinery lives there, shared by the reliability
tests and the bench scripts)::

    python scripts/cluster.py --replicas 2 --port 8080          # Ctrl-C stops everything
"""

import sys

from silica_harness.cluster import main

if __name__ == "__main__":
    sys.exit(main())
