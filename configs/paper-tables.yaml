# The paper's tables: reefmap tables --survey S --workdir W --config configs/paper-tables.yaml
# Every run of the matrix starts from this config (only what differs from configs/default.yaml);
# the `tables` section is the matrix (flows/present/tables.py TablesSpec; `reefmap run` ignores it).
run:
  max_workers: 2

monodepth:
  max_epochs: 40             # as configs/demo.yaml

baseline:
  colmap: true               # the COLMAP row of Tables I and III

tables:
  # Table I, "GTSAM with the paper's factors only": odometry + tag factors (runs until evaluate_trajectory)
  paper_factors: [graph.yaw_drift_correction=false, graph.depth_factors=false, graph.gravity_factors=false]
  # Table I, "GTSAM with our additions": yaw-drift fit, gravity and depth factors
  our_factors: [graph.yaw_drift_correction=true, graph.depth_factors=true, graph.gravity_factors=true]
  # Table II: one full run per row; they share every cached upstream stage
  table2:
    - name: 3DGS, reference poses, SfM init
      set: [splat.poses=reference, splat.init=sfm, splat.schedule=batch, splat.reopt=false]
    - name: 3DGS, graph poses, SfM init
      set: [splat.poses=graph, splat.init=sfm, splat.schedule=batch, splat.reopt=false]
    - name: 3DGS, graph poses, metric-depth init
      set: [splat.poses=graph, splat.init=monodepth, splat.schedule=batch, splat.reopt=false]
    - name: ReefMapGS, reference poses
      set: [splat.poses=reference, splat.init=monodepth, splat.schedule=incremental, splat.reopt=false]
    - name: ReefMapGS without re-optimisation
      set: [splat.poses=graph, splat.init=monodepth, splat.schedule=incremental, splat.reopt=false]
    - name: ReefMapGS
      set: [splat.poses=graph, splat.init=monodepth, splat.schedule=incremental, splat.reopt=true]
  reefmapgs: ReefMapGS       # the Table II row that is Table I's and Table III's ReefMapGS
