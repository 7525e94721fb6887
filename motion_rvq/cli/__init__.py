"""The commands, one module each (train, eval, tokenize, summarize, render), over `common`."""
