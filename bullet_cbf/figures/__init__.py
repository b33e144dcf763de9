"""Paper-style figures and videos of run, batch and reproduce folders."""
