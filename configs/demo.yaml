# The demo run: the built-in synthetic survey (reefmap demo), small and quick on 2 cores.
# Only what differs from configs/default.yaml.
run:
  max_workers: 2

monodepth:
  # Fine-tuning runs to max_epochs (the lr decays to 0 over them) or an early stop, never to a
  # clock (train_budget_s is a guard that fails). 40 epochs: the old 300 s hard stop ended the
  # demo's training after about 35 of 100 epochs on 2 cores; one epoch took 2.5 to 38 s here
  # (shared machine), so 40 epochs stay within the 3600 s guard even at 90 s per epoch.
  max_epochs: 40

# The ReefMapGS loop, kept small for a demo of a few minutes on 2 cores (the defaults in
# configs/default.yaml are the full recipe).
splat:
  map:
    iterations_per_frame: 5
    min_iterations: 60
  final:
    iterations_per_frame: 2
  densify:
    max_gaussians: 150000
