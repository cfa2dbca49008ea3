"""tools/sweep.py on a Ray cluster of two nodes: a head and a worker node started on this one machine
by Ray's own ray.cluster_utils.Cluster (one CPU each, on loopback), the sweep joining the head with
--address, the runs writing into one shared --out."""

from __future__ import annotations

import json
import os
import subprocess
import sys

import pytest
from conftest import ROOT, read_csv
from test_sweep import TINY, snapshot


@pytest.fixture
def two_nodes():
    """A head and a worker node of one CPU each; this process starts them and connects no driver."""
    from ray.cluster_utils import Cluster

    cluster = Cluster(initialize_head=True, head_node_args={"num_cpus": 1, "node_ip_address": "127.0.0.1",
                                                            "include_dashboard": False})  # fmt: skip
    try:
        cluster.add_node(num_cpus=1, node_ip_address="127.0.0.1")
        cluster.wait_for_nodes()
        yield cluster
    finally:
        cluster.shutdown()


@pytest.mark.slow
@pytest.mark.xdist_group("ray")  # with the other Ray tests: one Ray at a time on the 2 cores
def test_a_sweep_on_two_nodes_runs_on_both_and_the_same_command_finds_them_done(two_nodes, tmp_path):
    out = tmp_path / "shared"
    command = [sys.executable, str(ROOT / "tools" / "sweep.py"), "--scripts", "td3", "--env-ids", "Hopper-v5",
               "--alphas", "0", "--seeds", "1", "2", "--address", two_nodes.address, "--out", str(out), "--",
               "--total-timesteps", "200", *TINY]  # fmt: skip
    # The cluster is on loopback; without this Ray would turn 127.0.0.1 into this machine's network address.
    env = {**os.environ, "RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER": "0"}
    first = subprocess.run(command, capture_output=True, text=True, timeout=300, env=env)
    assert first.returncode == 0, first.stdout + first.stderr
    assert first.stdout.splitlines()[0].startswith(
        f"sweep: 2 runs (0 already done) in {out}; 2 at once on {two_nodes.address} (2 CPUs, 0 GPUs)"
    )
    assert all(line.startswith("sweep: ") for line in first.stderr.splitlines() if line.strip())  # its bar, no Ray
    record = json.loads((out / "sweep.json").read_text())
    assert (record["ray"]["nodes"], record["ray"]["CPU"], record["summary"]["done"]) == (2, 2, 2)
    runs = record["runs"].values()
    # One CPU a node and both runs at once: Ray had to place one on each.
    assert sorted(e["node_id"] for e in runs) == sorted(n.node_id for n in two_nodes.list_all_nodes())
    for entry in runs:
        assert [int(r["step"]) for r in read_csv(out / entry["dir"] / "evaluations.csv")] == [0, 100, 200]
        assert "=== attempt 1 (new) on " in (out / entry["log"]).read_text()
    before = snapshot(out)
    second = subprocess.run(command, capture_output=True, text=True, timeout=300, env=env)
    assert second.returncode == 0, second.stdout + second.stderr
    assert "sweep: 2 runs (2 already done)" in second.stdout
    assert snapshot(out) == before  # nothing ran again
