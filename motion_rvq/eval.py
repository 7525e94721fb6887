"""`python -m motion_rvq.eval`: the motion-rvq-eval command (motion_rvq/cli/eval.py)."""

from motion_rvq.cli.eval import cli

if __name__ == "__main__":
    cli()
