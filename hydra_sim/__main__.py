import sys

from hydra_sim.cli import main

sys.exit(main())
