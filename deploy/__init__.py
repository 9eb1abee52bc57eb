"""deploy: launching and supervising processes, configs, credentials, recordings."""
