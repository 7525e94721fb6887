"""`python -m motion_rvq.train`: the motion-rvq-train command (motion_rvq/cli/train.py)."""

from motion_rvq.cli.train import cli

if __name__ == "__main__":
    cli()
