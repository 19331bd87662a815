"""Labelling on synthetic blob sets: exact projections of known poses plus centroid noise and false blobs.

The truth is the pose that made the blobs: a labelling is right when every labelled blob is the
projection of that emitter.
"""
import numpy as np
import pytest

from pipeline.camera import load_camera
from pipeline.label import (LabelConfig, associate, blink_on, code_compatibility, expected_visible,
                            label_by_codes, search)
from pipeline.target import Emitter, Target, load_target

COLOURS = {(1, 1): (1.0, 0.0, 0.0), (1, -1): (0.0, 1.0, 0.0), (-1, 1): (0.0, 0.0, 1.0), (-1, -1): (1.0, 1.0, 1.0)}


def coloured(name):
    t = load_target(name)
    ems = [Emitter(e.id, e.position, e.normal, e.half_angle_deg,
                   COLOURS[(1 if e.position[0] > 0 else -1, 1 if e.position[1] > 0 else -1)]) for e in t.emitters]
    return Target(name + "-rgb", ems, box=t.box)


def rot(rng):
    q = rng.normal(size=4)
    q /= np.linalg.norm(q)
    x, y, z, w = q
    return np.array([[1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
                     [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
                     [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)]])


def scene(target, cam, rng, n_false=3, noise=0.1, rng_m=(1.5, 6.0)):
    """Blobs of a random pose with >= 4 visible emitters >= 4 px apart: (uv, colours, truth blob_of, R, t)."""
    while True:
        R = rot(rng)
        z = rng.uniform(*rng_m)
        t = np.array([rng.uniform(-0.25, 0.25) * z, rng.uniform(-0.2, 0.2) * z, z])
        vis = expected_visible(target, R, t, cam)
        uv = cam.project(target.positions @ R.T + t)
        if vis.sum() < 4:
            continue
        d = np.linalg.norm(uv[vis][:, None] - uv[vis][None], axis=-1)
        np.fill_diagonal(d, np.inf)
        if d.min() >= 4:
            break
    ids = np.flatnonzero(vis)
    pts = uv[ids] + rng.normal(0, noise, (len(ids), 2))
    cols = np.array([target.emitters[i].colour or (1, 1, 1) for i in ids], float)
    # false blobs (stars: white) anywhere in the frame, at least 6 px from every emitter
    fb = []
    while len(fb) < n_false:
        p = rng.uniform([0, 0], [cam.width - 1, cam.height - 1])
        if np.min(np.linalg.norm(uv[ids] - p, axis=1)) > 6:
            fb.append(p)
    allp = np.vstack([pts] + ([np.array(fb)] if fb else []))
    allc = np.vstack([cols, np.ones((len(fb), 3))])
    perm = rng.permutation(len(allp))
    truth = np.full(len(target), -1)
    for new, old in enumerate(perm):
        if old < len(ids):
            truth[ids[old]] = new
    return allp[perm], allc[perm], truth, R, t


@pytest.mark.parametrize("name", ["3u", "1u"])
def test_search_labels_coloured_targets_with_false_blobs(name):
    target, cam = coloured(name), load_camera("lowcost640")
    rng = np.random.default_rng(12)
    right = 0
    n = 60
    for _ in range(n):
        uv, col, truth, R, t = scene(target, cam, rng)
        comp = code_compatibility(target, col, len(uv))
        lab = search(target, cam, uv, cam.bearings(uv), LabelConfig(), comp)
        assert lab.ok
        m = lab.blob_of >= 0
        # every label given is right (an emitter may go unlabelled, never mislabelled)
        right += bool(np.all(lab.blob_of[m] == truth[m]) and m.sum() >= 4)
    assert right >= 0.99 * n


def test_search_without_codes_is_right_up_to_the_box_symmetry():
    """Eight identical emitters on a box: the labels are only defined up to the body's symmetries,
    and the search says so (ambiguous) while its pose explains every blob."""
    target, cam = load_target("3u"), load_camera("lowcost640")
    rng = np.random.default_rng(13)
    for _ in range(10):
        uv, _, truth, R, t = scene(target, cam, rng, n_false=0)
        lab = search(target, cam, uv, cam.bearings(uv))
        assert lab.ok and lab.inliers == (truth >= 0).sum()
        assert lab.ambiguous
        pred = cam.project(target.positions @ lab.R.T + lab.t)
        m = lab.blob_of >= 0
        assert np.max(np.linalg.norm(pred[m] - uv[lab.blob_of[m]], axis=1)) < 1.0


def test_search_is_bounded_with_many_blobs():
    target, cam = coloured("3u"), load_camera("lowcost640")
    rng = np.random.default_rng(14)
    uv, col, truth, R, t = scene(target, cam, rng, n_false=40)
    cfg = LabelConfig(max_search_blobs=10)
    lab = search(target, cam, uv, cam.bearings(uv), cfg, code_compatibility(target, col, len(uv)))
    m = 10
    bound = m * (m - 1) * (m - 2) * len(target.triples) * 4
    assert lab.hypotheses <= bound


def test_associate_from_a_predicted_pose():
    target, cam = coloured("3u"), load_camera("lowcost640")
    rng = np.random.default_rng(15)
    for _ in range(20):
        uv, col, truth, R, t = scene(target, cam, rng)
        # prediction a little off (motion between frames)
        Rp = R @ np.array([[1, -0.01, 0], [0.01, 1, 0], [0, 0, 1]])
        tp = t + [0.003, -0.002, 0.01]
        bo = associate(target, cam, uv, Rp, tp, 3.0, code_compatibility(target, col, len(uv)))
        m = bo >= 0
        assert m.sum() >= 4 and np.all(bo[m] == truth[m])


def test_codes_alone_label_when_unique():
    ems = [Emitter(f"E{n}", p, colour=c) for n, (p, c) in enumerate(zip(
        [[0, 0, 0], [0.1, 0, 0], [0.1, 0.2, 0], [0, 0.2, 0]],
        [(1, 0, 0), (0, 1, 0), (0, 0, 1), (1, 1, 0)]))]
    target = Target("rgby", ems)
    cols = np.array([(0, 0.95, 0.05), (1, 0.02, 0), (0.9, 1.0, 0), (0, 0.1, 1)])
    comp = code_compatibility(target, cols, 4)
    assert list(label_by_codes(comp)) == [1, 0, 3, 2]
    # two blobs of the same colour: the codes alone cannot decide
    assert label_by_codes(code_compatibility(target, cols[[0, 0, 2, 3]], 4)) is None


def test_blink_code_removes_dark_emitters():
    t = load_target("rect")
    ems = [Emitter(e.id, e.position, e.normal, e.half_angle_deg, blink=b)
           for e, b in zip(t.emitters, ["10", "1", "01", None])]
    target = Target("blinky", ems)
    assert list(blink_on(target, 0)) == [True, True, False, True]
    assert list(blink_on(target, 1)) == [False, True, True, True]
    comp = code_compatibility(target, None, 2, frame_index=0)
    assert comp.shape == (2, 4) and not comp[:, 2].any() and comp[:, [0, 1, 3]].all()


def test_too_few_blobs_gives_no_labels():
    target, cam = coloured("3u"), load_camera("lowcost640")
    uv = np.array([[100.0, 100.0], [120.0, 100.0]])
    lab = search(target, cam, uv, cam.bearings(uv))
    assert not lab.ok and np.all(lab.blob_of == -1)


def test_colour_plus_white_stays_compatible_with_its_emitter():
    """A glint or the lit body merged into a spot adds white: the blob must still fit its emitter's colour
    (and only emitters whose lit channels it covers)."""
    ems = [Emitter(f"E{n}", p, colour=c) for n, (p, c) in enumerate(zip(
        [[0, 0, 0], [0.1, 0, 0], [0.1, 0.2, 0], [0, 0.2, 0]],
        [(1, 0, 0), (0, 1, 0), (0, 0, 1), (1, 1, 1)]))]
    target = Target("rgbw", ems)
    cols = np.array([(0.46, 1.0, 0.46),  # green + white
                     (1.0, 0.6, 0.6),  # red + white
                     (0.98, 1.0, 0.95),  # white
                     (0.1, 0.1, 1.0)])  # blue
    comp = code_compatibility(target, cols, 4, colour_tol=0.5)
    assert comp[0, :3].tolist() == [False, True, False]  # (white too, by the colour distance alone)
    assert comp[1, :3].tolist() == [True, False, False]
    assert comp[2].tolist() == [False, False, False, True]
    assert comp[3].tolist() == [False, False, True, False]


@pytest.mark.parametrize("name", ["1u", "3u"])
def test_vertex_visibility_shortcut_equals_the_segment_test(name):
    """Emitters on box vertices use a corner test for self-occlusion; it must agree with the general
    segment-against-box test on random poses."""
    import cv2
    import pipeline.label as L

    rng = np.random.default_rng(5)
    T = coloured(name)
    Rs = np.array([cv2.Rodrigues(rng.normal(0, 2, 3))[0] for _ in range(3000)])
    ts = np.c_[rng.normal(0, 0.3, (3000, 2)), rng.uniform(0.3, 10, 3000)]
    assert L._vertex_signs(T) is not None
    fast = expected_visible(T, Rs, ts, None, None, 10.0)
    T.__dict__["_orthopose_label_cache"][("vertex_signs", id(T.emitters), len(T.emitters))] = None
    slow = expected_visible(T, Rs, ts, None, None, 10.0)
    assert 0.2 < fast.mean() < 0.8 and np.array_equal(fast, slow)


def test_a_glint_on_an_emitter_is_no_ambiguity():
    """A second spot a pixel from an emitter (a glint on it) gives two equally good labellings that differ
    only in which spot that emitter takes: the identities are the same, so the frame is not 'ambiguous'."""
    target, cam = coloured("1u"), load_camera("lowcost640")
    rng = np.random.default_rng(31)
    for _ in range(20):
        uv, col, truth, R, t = scene(target, cam, rng, n_false=0, noise=0.05)
        e = int(np.flatnonzero(truth >= 0)[0])
        ang = rng.uniform(0, 2 * np.pi)
        uv2 = np.vstack([uv, uv[truth[e]] + 0.9 * np.array([np.cos(ang), np.sin(ang)])])
        col2 = np.vstack([col, col[truth[e]]])
        comp = code_compatibility(target, col2, len(uv2))
        lab = search(target, cam, uv2, cam.bearings(uv2), LabelConfig(), comp)
        assert lab.ok and not lab.ambiguous
        m = lab.blob_of >= 0
        proj = cam.project(target.positions @ R.T + t)
        assert np.all(np.linalg.norm(uv2[lab.blob_of[m]] - proj[m], axis=1) < 1.2)


def test_associate_ignores_a_glint_at_a_stale_prediction():
    """The prediction is a frame old: every emitter moved ~2 px the same way.  A glint sitting right at
    the stale prediction of an emitter the prediction wrongly calls visible must not be taken for it."""
    target, cam = coloured("1u"), load_camera("lowcost640")
    rng = np.random.default_rng(32)
    R, t = rot(rng), np.array([0.02, -0.01, 1.5])
    vis = expected_visible(target, R, t, cam)
    proj = cam.project(target.positions @ R.T + t)
    shift = np.array([1.6, -1.1])
    pred = proj - shift  # where the stale pose puts every emitter
    hidden = int(np.flatnonzero(~vis)[0])
    ids = np.flatnonzero(vis)
    uv = np.vstack([proj[ids], pred[hidden] + [0.3, 0.2]])  # the true spots, then the glint
    vis_pred = vis.copy()
    vis_pred[hidden] = True
    for check in (False, True):
        bo = associate(target, cam, uv, R, t, 3.0, pred_uv=pred, visible=vis_pred, shift_check=check)
        assert np.all(bo[ids] == np.arange(len(ids)))
        assert (bo[hidden] == len(ids)) != check  # taken without the check, left alone with it
