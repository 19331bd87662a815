"""Targets: presets, YAML round trip, right-angle triples and their frames."""
import numpy as np
import pytest
import yaml

from pipeline.errors import UserError
from pipeline.target import box_target, find_right_angle_triples, load_target, rect_target


@pytest.mark.parametrize("name, ext", [("1u", [0.1, 0.1, 0.1135]), ("3u", [0.1, 0.1, 0.3405])])
def test_box_presets_have_emitters_at_the_eight_vertices(name, ext):
    t = load_target(name)
    assert len(t) == 8
    np.testing.assert_allclose(np.sort(np.abs(t.positions), axis=0), np.tile(np.array(ext) / 2, (8, 1)))
    assert len(set(map(tuple, t.positions))) == 8


def test_rect_preset_is_the_thesis_rectangle():
    t = load_target("rect")
    P = t.positions
    assert P.shape == (4, 3) and np.all(P[:, 2] == 0)
    # 4 corners, each the right-angle vertex of one triple
    assert sorted(tr.j for tr in t.triples) == [0, 1, 2, 3]
    assert all({round(tr.a, 9), round(tr.b, 9)} == {0.1, 0.3} for tr in t.triples)


def test_triple_frames_map_canonical_points_onto_the_body():
    for t in (load_target("3u"), load_target("1u"), rect_target(0.2, 0.5)):
        for tr in t.triples:
            canon = np.array([[0, 0, 0], [tr.a, 0, 0], [tr.a, tr.b, 0]], float)
            body = canon @ tr.R_body_canon.T + tr.t_body_canon
            np.testing.assert_allclose(body, t.positions[list(tr.indices)], atol=1e-12)
            np.testing.assert_allclose(tr.R_body_canon.T @ tr.R_body_canon, np.eye(3), atol=1e-12)
            assert np.linalg.det(tr.R_body_canon) == pytest.approx(1.0)


def test_every_right_angle_of_a_cube_is_found_once():
    # brute force over all ordered triples: independent of the enumeration code
    P = box_target("cube", [1, 1, 1]).positions
    expected = set()
    for j in range(8):
        for i in range(8):
            for k in range(i + 1, 8):
                if len({i, j, k}) == 3 and abs(np.dot(P[j] - P[i], P[k] - P[j])) < 1e-9:
                    expected.add((i, j, k))
    got = {tr.indices for tr in find_right_angle_triples(P)}
    assert got == expected
    assert len(got) == 48  # 8 corners x 3 edge pairs + 24 edge/face-diagonal pairs


def test_yaml_round_trip(tmp_path):
    t = load_target("3u")
    p = tmp_path / "t.yaml"
    t.save(p)
    back = load_target(str(p))
    assert back.ids == t.ids
    np.testing.assert_array_equal(back.positions, t.positions)
    np.testing.assert_array_equal(back.box, t.box)


def test_custom_yaml_with_identity_codes(tmp_path):
    doc = {"name": "x", "emitters": [
        {"id": "A", "position": [0, 0, 0], "colour": [1, 0, 0]},
        {"id": "B", "position": [0.1, 0, 0], "blink": "1101"},
        {"id": "C", "position": [0.1, 0.2, 0]},
        {"id": "D", "position": [0, 0.2, 0], "normal": [0, 0, 2], "half_angle_deg": 60},
    ]}
    p = tmp_path / "t.yaml"
    p.write_text(yaml.safe_dump(doc))
    t = load_target(str(p))
    assert t.emitters[0].colour == (1.0, 0.0, 0.0)
    assert t.emitters[1].blink == "1101"
    np.testing.assert_allclose(t.emitters[3].normal, [0, 0, 1])
    assert len(t.triples) == 4


@pytest.mark.parametrize("text, msg", [
    ("emitters: [", "not valid YAML"),
    ("- 1\n- 2\n", "expected a mapping"),
    ("emitters: []\n", "non-empty list"),
    ("emitters:\n  - {id: a}\n", "needs at least 'position'"),
    ("emitters:\n  - {id: a, position: [0, 0]}\n", "3 finite numbers"),
    ("emitters:\n  - {id: a, position: [0, 0, .nan]}\n", "3 finite numbers"),
    ("emitters:\n  - {id: a, position: [0, 0, x]}\n", "list of 3 numbers"),
    ("emitters:\n  - {id: a, position: [0,0,0]}\n  - {id: a, position: [1,0,0]}\n  - {id: b, position: [1,1,0]}\n",
     "unique"),
    ("emitters:\n  - {id: a, position: [0,0,0]}\n  - {id: b, position: [1,0,0]}\n", "at least 3"),
    ("emitters:\n  - {id: a, position: [0,0,0], blink: '12'}\n", "blink"),
])
def test_malformed_yaml_is_a_clear_error(tmp_path, text, msg):
    p = tmp_path / "bad.yaml"
    p.write_text(text)
    with pytest.raises(UserError, match=msg):
        load_target(str(p))


def test_unknown_preset_names_the_presets():
    with pytest.raises(UserError, match="1u"):
        load_target("6u")
