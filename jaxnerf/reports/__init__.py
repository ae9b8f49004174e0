"""What the reports share: a run folder read back, seed spread, the paper's figures."""
