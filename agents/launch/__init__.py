"""Starting a run: resolve it against the dataset, start the broker and the agents, drive the clock, summarise."""
