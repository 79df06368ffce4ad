# The demo run: the built-in synthetic survey (reefmap demo), small and quick on 2 cores.
# Only what differs from configs/default.yaml.
run:
  max_workers: 2
