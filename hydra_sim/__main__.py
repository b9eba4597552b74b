import sys

from hydra_sim.cli import cli

sys.exit(cli())
