"""Training glue: the LightningModule, one run (`fit`), its callbacks, checkpoints, logging and media."""
