"""The stage graph is declared once (flows/pipeline.py): walk it, and check that every reader of
the graph (the flow's wiring, the ring subflow, run.until, the nodes' @stage specs) agrees with it."""
from __future__ import annotations

import pytest

from flows import pipeline
from flows.pipeline import DECLS, GRAPH, STAGES, STOP_POINTS, group_needs, group_stages, upstream


def test_every_input_is_produced_upstream():
    seen: set[str] = set()
    for group, decls in GRAPH:
        for d in decls:
            for i in d.inputs:
                assert i in DECLS, f"{d.name} reads {i}, which no stage declares"
                assert i in seen, f"{d.name} (group {group}) reads {i}, declared after it"
            assert set(d.optional) <= set(d.inputs), d
            seen.add(d.name)
    assert len(seen) == len(STAGES), "a stage is declared twice"


def test_every_stage_is_reachable_from_the_survey():
    roots = [s for s in STAGES if not DECLS[s].inputs]
    assert roots == ["ingest"]
    reach = {"ingest"}
    grew = True
    while grew:   # forward from the root along the declared inputs
        new = {s for s in STAGES if s not in reach and set(DECLS[s].inputs) & reach}
        reach |= new
        grew = bool(new)
    assert reach == set(STAGES), sorted(set(STAGES) - reach)
    for s in STAGES:
        assert upstream(s)[0] == "ingest" and upstream(s)[-1] == s


def test_a_group_reads_only_earlier_groups_and_optional_inputs_are_switchable():
    order = {g: k for k, g in enumerate(STOP_POINTS)}
    for g in STOP_POINTS:
        for n in group_needs(g):
            assert order[pipeline.GROUP_OF[n]] < order[g], (g, n)
        assert group_stages(g)[-1] == g, "a group is named by its last stage (run.until's names)"
    for s in STAGES:
        for o in DECLS[s].optional:
            assert pipeline.GROUP_OF[o] in pipeline.GROUP_SWITCHES, (s, o)


def test_the_flow_s_wiring_and_the_nodes_agree_with_the_declaration():
    from flows import reconstruct, ring_loop
    from flows.config import STOP_POINTS as UNTIL, RunSection
    from flows.stage import _SPECS

    assert set(reconstruct.GROUPS) == set(STOP_POINTS)
    for g, wiring in reconstruct.GROUPS.items():
        assert wiring.needs == group_needs(g), g
    assert ring_loop.STAGES == group_stages(ring_loop.GROUP)
    assert ring_loop.RING_STEP.name == pipeline.RING_STAGE and pipeline.RING_STAGE in ring_loop.STAGES
    assert UNTIL == STOP_POINTS
    assert RunSection.model_fields["until"].annotation.__args__[0].__args__ == STOP_POINTS
    nodes = {s.name for s in _SPECS if s.fn.__module__.startswith("flows.nodes.")}
    assert nodes == set(STAGES), (sorted(nodes - set(STAGES)), sorted(set(STAGES) - nodes))


def test_table_iii_needs_what_the_graph_says():
    from flows.present import tables

    assert tuple(tables.METHODS["ReefMapGS"]) == upstream("splat")
    assert tuple(tables.METHODS["GTSAM pose graph"]) == upstream("graph")
    assert tuple(tables.METHODS["EKF dead reckoning"]) == upstream("ekf")
    assert tuple(tables.METHODS["COLMAP"]) == upstream("baseline.colmap")


def test_a_stage_reading_an_undeclared_artifact_fails_before_any_work(tmp_path):
    """The wiring cannot drift from the declaration: a declared stage handed an artifact of a stage
    it does not declare as an input stops with an error that names both and where to declare it."""
    from flows.nodes.splat import rings
    from stages.splat.config import RingsSection
    from storage.errors import StageError
    from storage.store import Manifest

    def art(stage: str) -> Manifest:
        return Manifest(stage=stage, key="k", root=str(tmp_path), inputs={}, config={}, code_version="",
                        files=(), figures={}, created_s=0.0, wall_s=0.0)

    with pytest.raises(StageError, match=r"rings read the artifacts of \['baseline.colmap'\].*flows/pipeline.py"):
        rings.run(None, RingsSection(), ingest=art("ingest"), graph=art("baseline.colmap"), rectify=art("rectify"),
                  monodepth=art("monodepth"), poses="graph", max_time_diff_s=0.02)
    assert pipeline.check_reads("rings", {"ingest", "graph", "rectify", "monodepth"}) is None
    assert pipeline.check_reads("toy_stage_of_a_test", {"anything"}) is None
