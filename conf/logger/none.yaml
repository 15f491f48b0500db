# No logger: logger=none (or ~logger). Hydra does not accept logger=null for a config group.
