"""Input resampling and the Predictor."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from hdmap.data import open_sequence
from hdmap.data.simulate.log import AV2_RING_FRONT_CENTER
from hdmap.errors import ConfigError
from hdmap.model import FTVP
from hdmap.model.checkpoint import save_checkpoint
from hdmap.model.config import InputConfig
from hdmap.predict import InputWarp, Predictor


@pytest.mark.parametrize("scale", [0.25, 0.125, 1.0])
def test_input_warp_puts_a_ground_point_where_the_input_camera_sees_it(scale):
    source = AV2_RING_FRONT_CENTER.scaled(scale)
    warp = InputWarp(InputConfig())
    target = warp.camera(source)
    point = np.array([[12.0, 1.5, 0.0]])            # ego frame, on the road ahead
    uv_src, _ = source.project_ego(point)
    uv_dst, _ = target.project_ego(point)
    image = np.zeros((source.height_px, source.width_px, 3), np.uint8)
    u, v = np.round(uv_src[0]).astype(int)
    r = max(2, int(6 * scale))
    image[v - r:v + r + 1, u - r:u + r + 1] = 255
    out = warp(image, source)
    assert out.shape == (256, 256, 3)
    rows, cols = np.nonzero(out[:, :, 0] > 60)
    weights = out[rows, cols, 0].astype(float)
    centre = np.array([np.average(cols, weights=weights), np.average(rows, weights=weights)])
    # The dot's centre is rounded to a whole source pixel: allow that, scaled to the input.
    assert np.linalg.norm(centre - uv_dst[0]) < 0.7 * target.fx_px / source.fx_px + 0.3


def test_predictor_returns_probabilities_on_the_grid(tmp_path, sim_log, grid_model_config):
    torch.manual_seed(0)
    path = tmp_path / "w.pt"
    save_checkpoint(path, FTVP(grid_model_config), epoch=0, metrics={})
    predictor = Predictor(path, batch_size=3)
    sequence = open_sequence(sim_log)
    results = list(predictor.predict(sequence.frames(stop=5)))
    assert [f.index for f, _ in results] == [0, 1, 2, 3, 4]
    for frame, prediction in results:
        assert prediction.probabilities.shape == (2, 256, 256)
        assert prediction.probabilities.dtype == np.float32
        assert 0.0 <= prediction.probabilities.min() and prediction.probabilities.max() <= 1.0
        assert prediction.visible.shape == (256, 256) and 0.1 < prediction.visible.mean() < 0.9
        assert prediction.timestamp_ns == frame.timestamp_ns
    # Same frames, batch of one: the same numbers (inference is deterministic).
    single = Predictor(path, batch_size=1)
    again = list(single.predict(sequence.frames(stop=2)))
    np.testing.assert_allclose(again[1][1].probabilities, results[1][1].probabilities, atol=1e-5)


def test_predictor_refuses_another_config(tmp_path, grid_model_config, tiny_model_config):
    path = tmp_path / "w.pt"
    save_checkpoint(path, FTVP(grid_model_config), epoch=0, metrics={})
    with pytest.raises(ConfigError, match="trained with config"):
        Predictor(path, config=tiny_model_config)
