"""How runs are run: resuming a run directory, a sweep job's state, the data a checkpoint was
trained on, the ranks a DDP launcher starts, and what a sweep reports."""
