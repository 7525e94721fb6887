"""`python -m motion_rvq.tokenize`: the motion-rvq-tokenize command (motion_rvq/cli/tokenize.py)."""

from motion_rvq.cli.tokenize import cli

if __name__ == "__main__":
    cli()
