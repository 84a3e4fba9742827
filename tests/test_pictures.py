"""The episode pictures: which word's attention a frame shows, the attention's fixed colour scale, and a frame's
panels (the house with the reference path, goal circle and agent path; the instruction with that word)."""

from __future__ import annotations

from types import SimpleNamespace

import numpy as np
import torch

from cm2_habitat.models import decode_waypoints
from cm2_habitat.pictures import (
    EpisodeView,
    attention_image,
    current_landmark,
    landmark_tokens,
    step_picture,
)
from habitat_extensions.conventions import MapGeometry
from habitat_extensions.semantics import MPCAT40_ID
from habitat_extensions.task.gt_maps import SceneMap
from habitat_extensions.task.visualization import AGENT_PATH_COLOR, GOAL_COLOR, REFERENCE_PATH_COLOR

TOKENS = ["[CLS]", "walk", "past", "the", "sofa", "to", "the", "bed", "and", "stop", "[SEP]"]


def test_the_current_landmark_is_the_object_word_the_map_attends_to_most() -> None:
    assert landmark_tokens(TOKENS) == [4, 7]
    assert landmark_tokens(["go", "to", "the", "##bed", "other", "floor"]) == []  # pieces and non-objects
    attention = np.full((144, len(TOKENS)), 1.0 / len(TOKENS))
    attention[:, 7] *= 2.0  # "bed" gets twice its share everywhere
    attention[:10, 1] = 0.9  # a non-landmark word ("walk") is never chosen
    assert current_landmark(attention, TOKENS) == 7
    assert current_landmark(attention, ["[CLS]", "walk", "[SEP]"]) is None


def test_attention_colours_are_on_one_fixed_scale() -> None:
    n = 10
    uniform = attention_image(np.full(144, 1.0 / n), n, 48)
    assert uniform.shape == (48, 48, 3) and (uniform == 255).all()  # as much as every other word: white
    strong = attention_image(np.full(144, 8.0 / n), n, 48)
    assert (strong.reshape(-1, 3) == (255, 0, 0)).all()  # 8x its share: full red, in any frame
    weak = attention_image(np.full(144, 1.0 / (8 * n)), n, 48)
    r, g, b = weak.reshape(-1, 3)[0]
    assert b == 255 and r == 0 and g < 120  # an eighth of its share: blue


def _scene_map() -> SceneMap:
    ids = np.full((200, 200), MPCAT40_ID["floor"], dtype=np.int16)  # 10 m x 10 m of floor at 5 cm
    ids[:, :5] = MPCAT40_ID["wall"]
    return SceneMap(ids, origin_xz=np.array([0.0, 0.0]), cell_size=0.05)


def test_a_frame_shows_the_house_goal_paths_and_the_highlighted_word() -> None:
    geometry = MapGeometry(size=64)
    episode = SimpleNamespace(
        start_position=[2.0, 0.0, 2.0],
        reference_path=[[2.0, 0.0, 2.0], [5.0, 0.0, 2.0], [5.0, 0.0, 6.0]],
        goals=[SimpleNamespace(position=[5.0, 0.0, 6.0])],
        instruction=SimpleNamespace(instruction_text="walk past the sofa to the bed and stop"),
    )
    view = EpisodeView.of(_scene_map(), episode, TOKENS)
    r0, r1, c0, c1 = view.crop
    assert r1 - r0 == c1 - c0 > 0  # square, holding the 3 m circle around the goal
    heatmaps = torch.rand(1, 10, geometry.heatmap_size, geometry.heatmap_size)
    attention = torch.full((1, 16, len(TOKENS)), 1.0 / len(TOKENS))
    attention[0, :, 4] *= 4.0
    outputs = {"waypoint_heatmaps": heatmaps, "path_attention": attention}
    decoded = decode_waypoints(heatmaps, geometry)
    path = np.array([[2.0, 0.0, 2.0], [3.0, 0.0, 2.0], [3.5, 0.0, 2.5]])
    frames = [
        step_picture(
            np.zeros((32, 32, 3), np.uint8), outputs, decoded, 0, geometry, None, view, path[: t + 1],
            np.array([path[t, 0], path[t, 2], 0.3]), t,
        )
        for t in range(3)
    ]  # fmt: skip
    assert len({f.shape for f in frames}) == 1  # one size per episode: the GIF's frames line up
    frame = frames[-1]
    assert frame.shape[1] == 4 * geometry.size and frame.shape[0] > 16 + geometry.size
    panels = frame[16 : 16 + geometry.size]  # under the titles
    house = panels[:, geometry.size : 2 * geometry.size].reshape(-1, 3)
    for color in (GOAL_COLOR, REFERENCE_PATH_COLOR, AGENT_PATH_COLOR):
        assert (np.abs(house.astype(int) - color).sum(1) < 60).any(), color
    attention_panel = panels[:, 3 * geometry.size :].reshape(-1, 3).astype(int)
    assert ((attention_panel[:, 0] > 200) & (attention_panel[:, 2] < 150)).any()  # "sofa" at 4x: red
    band = frame[16 + geometry.size :].reshape(-1, 3).astype(int)
    assert ((band[:, 0] > 150) & (band[:, 1] < 60) & (band[:, 2] < 60)).any()  # the word in red
