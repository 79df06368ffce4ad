# The paper's tables (reefmap tables --survey S --workdir W --config configs/paper-tables.yaml).
# Every run of the table matrix starts from this config; the matrix itself (Table I's graph
# variants, Table II's splat switches) is the `tables` section of flows/tables.py's TablesSpec,
# overridable below under `tables:` (read by `reefmap tables` only; `reefmap run` ignores it).
# Only what differs from configs/default.yaml.
run:
  max_workers: 2

monodepth:
  max_epochs: 40             # as configs/demo.yaml

baseline:
  colmap: true               # the COLMAP row of Tables I and III
