"""smerl_dmc: foundations (replay, networks, loop, evaluation, checkpoints, metrics)."""
