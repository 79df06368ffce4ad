# The demo run: the built-in synthetic survey (reefmap demo), small and quick on 2 cores.
# Only what differs from configs/default.yaml.
run:
  max_workers: 2

monodepth:
  # Fine-tuning runs to max_epochs (the lr decays to 0 over them) or an early stop, never to a
  # clock (train_budget_s is a guard that fails). 8 epochs: with the anchored training loss the
  # demo's best validation epoch was the 6th of 8, of 15 and of 40, and the held-out AbsRel of
  # the written maps 0.0081 / 0.0082 / 0.0081 (gain over the DVL plane 61 %), in 38 / 67 / 180 s.
  max_epochs: 8

splat:
  map:
    iterations_per_frame: 5
    min_iterations: 60
  final:
    iterations_per_frame: 2
  densify:
    max_gaussians: 150000

evaluate_render:
  # every held-out frame (Table II's columns), every 4th training frame (33 of the demo's 131)
  training_every: 4
