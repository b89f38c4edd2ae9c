"""The paper's experiments (reproduce), the benchmark (bench) and peer trackers (peers)."""
