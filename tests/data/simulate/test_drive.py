"""`--drive K`: the world from the seed, the drive (route, traffic, start time) from K."""

from __future__ import annotations

import json

import numpy as np
import pytest

from hdmap.data import open_sequence
from hdmap.data.simulate.log import DRIVE_INTERVAL_NS, START_NS, SimulationConfig, simulate_log
from hdmap.errors import ConfigError

SMALL = dict(frames=4, fps=10.0, camera_scale=0.1, traffic=2)


@pytest.fixture(scope="module")
def drives(tmp_path_factory):
    root = tmp_path_factory.mktemp("drives")
    for name, seed, drive in [("a0", 9, 0), ("a1", 9, 1), ("a2", 9, 2), ("b1", 10, 1)]:
        simulate_log(root / name, SimulationConfig(seed=seed, drive=drive, **SMALL), preview=False)
    return {name: open_sequence(root / name) for name in ("a0", "a1", "a2", "b1")}, root


def test_drives_of_one_seed_share_the_world_and_differ_in_the_drive(drives):
    seqs, _ = drives
    a0, a1, a2, b1 = seqs["a0"], seqs["a1"], seqs["a2"], seqs["b1"]
    assert a0.city == a1.city == a2.city == "SIM-9" and b1.city == "SIM-10"
    areas = [np.concatenate(s.vector_map.drivable_areas) for s in (a0, a1, a2)]
    assert np.array_equal(areas[0], areas[1]) and np.array_equal(areas[0], areas[2])
    assert not np.array_equal(areas[0], np.concatenate(b1.vector_map.drivable_areas))
    starts = [s.trajectory.translations_m[0, :2] for s in (a0, a1, a2)]
    assert min(np.linalg.norm(starts[i] - starts[j]) for i, j in [(0, 1), (0, 2), (1, 2)]) > 1.0
    for k, s in enumerate((a0, a1, a2)):
        assert s.timestamps_ns[0] == START_NS + k * DRIVE_INTERVAL_NS


def test_drive_0_writes_what_logs_always_were(drives):
    _, root = drives
    assert "drive" not in json.loads((root / "a0" / "simulation.json").read_text())["simulator"]
    assert json.loads((root / "a1" / "simulation.json").read_text())["simulator"]["drive"] == 1
    assert SimulationConfig(seed=9) == SimulationConfig(seed=9, drive=0)


@pytest.mark.parametrize("drive", [-1, 1.5, True])
def test_a_bad_drive_is_refused(drive):
    with pytest.raises(ConfigError, match="drive"):
        SimulationConfig(drive=drive)
