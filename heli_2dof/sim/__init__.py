"""The in-process closed loop: configs, scenarios, the sampled and continuous runners, batches, recording."""
