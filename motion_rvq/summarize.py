"""`python -m motion_rvq.summarize`: the motion-rvq-summarize command of motion_rvq.cli.summarize."""

from motion_rvq.cli.summarize import main

if __name__ == "__main__":
    raise SystemExit(main())
