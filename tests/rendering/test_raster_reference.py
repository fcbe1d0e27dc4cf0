"""The overlay's rasteriser and model blend pinned against the former implementations (reference_raster.py)
and a hand-computed triangle: the same fragments and the same pixels, exactly."""

from __future__ import annotations

import numpy as np
import pytest
import trimesh

from pipeline.geometry.transforms import from_euler
from pipeline.registration.preop import PreopModel
from pipeline.types import InstrumentDistance
from pipeline.rendering.overlay import RasterScratch, _raster_spans, model_colour, rasterize, rasterize_fragments

from . import reference_raster as ref
from .test_overlay import FAR, H, POSE, W, renderer

SIZE = (W, H)


def random_scene(rng: np.random.Generator, k: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Random triangles of every kind: big and tiny, off-screen, behind the near plane, degenerate, and with
    integer vertices (pixel centres exactly on edges and vertices, rows through vertices, horizontal edges,
    coplanar overlaps that tie in depth)."""
    n_v = int(rng.integers(3, 40))
    n_f = int(rng.integers(1, 60))
    if k % 4 == 0:                                   # large, crossing the image border: a few only
        uv, n_f = rng.uniform(-80, 720, (n_v, 2)), min(n_f, 4)
    elif k % 4 == 1:
        uv = rng.uniform(100, 130, (n_v, 2))
    else:
        uv = np.round(rng.uniform(-5, 30 if k % 4 == 2 else 120, (n_v, 2)))
    depth = rng.uniform(0.05, 0.2, n_v) if k % 3 else np.full(n_v, 0.1)   # constant: ties everywhere
    depth[rng.random(n_v) < 0.05] = -0.1
    faces = rng.integers(0, n_v, (n_f, 3))
    return uv, depth, faces


class TestAgainstReference:
    def test_random_scenes_same_face_image(self):
        rng = np.random.default_rng(7)
        covered = ties = 0
        for k in range(200):
            uv, depth, faces = random_scene(rng, k)
            expected = ref.face_image(uv, depth, faces, SIZE)
            np.testing.assert_array_equal(rasterize(uv, depth, faces, SIZE), expected, err_msg=f"scene {k}")
            pix, _ = ref.rasterize_fragments(uv, depth, faces, SIZE)
            covered += len(np.unique(pix))
            ties += len(pix) - len(np.unique(pix))
        # The scenes exercise what they are meant to: many pixels, and tied fragments the new code resolves.
        assert covered > 1_000_000 and ties > 10_000, (covered, ties)

    def test_one_fragment_per_pixel(self):
        rng = np.random.default_rng(8)
        for k in range(50):
            pix, face = rasterize_fragments(*random_scene(rng, k), SIZE)
            assert len(np.unique(pix)) == len(pix) and face.dtype == np.int32

    def test_kept_scratch_buffers_same_fragments(self):
        # The renderer's path: buffers kept between calls, also when overlapping fronts make more fragments
        # than the image has pixels (three triangles covering all of an 8 x 8 image).
        rng = np.random.default_rng(9)
        small = (8, 8)
        scratch, scratch_small = RasterScratch(SIZE), RasterScratch(small)
        cover = (np.array([[-1.0, -1.0], [30.0, -1.0], [-1.0, 30.0]] * 3), np.repeat([0.3, 0.2, 0.1], 3),
                 np.arange(9).reshape(3, 3))
        for k, (scene, size, buf) in enumerate([(random_scene(rng, k), SIZE, scratch) for k in range(40)]
                                               + [(cover, small, scratch_small)]):
            spans = _raster_spans(*scene, size, scratch=buf)
            got = np.full(size[0] * size[1], -1, np.int32)
            if spans is not None:
                got[spans.pix] = spans.face
            np.testing.assert_array_equal(got.reshape(size[1], size[0]), ref.face_image(*scene, size), err_msg=str(k))
        assert set(got.tolist()) == {2}

    def test_hand_computed_triangle(self):
        # (0.5, 0.5), (4.5, 0.5), (0.5, 4.5): the pixel centres (u, v) with u, v >= 1 and u + v <= 5 (the
        # hypotenuse u + v = 5 is inclusive): rows 1..4 hold 4, 3, 2, 1 pixels.
        uv = np.array([[0.5, 0.5], [4.5, 0.5], [0.5, 4.5]])
        ids = rasterize(uv, np.full(3, 0.1), np.array([[0, 1, 2]]), SIZE)
        v, u = np.nonzero(ids == 0)
        assert sorted(zip(v.tolist(), u.tolist())) == [(a, b) for a in range(1, 5) for b in range(1, 6 - a)]
        assert (ids >= 0).sum() == 10

    def test_nearer_of_two_overlapping_wins_and_ties_go_to_the_later(self):
        uv = np.array([[10.0, 10.0], [40.0, 10.0], [10.0, 40.0]] * 2)
        faces = np.array([[0, 1, 2], [3, 4, 5]])
        near_second = rasterize(uv, np.array([0.2] * 3 + [0.1] * 3), faces, SIZE)
        near_first = rasterize(uv, np.array([0.1] * 3 + [0.2] * 3), faces, SIZE)
        tie = rasterize(uv, np.full(6, 0.1), faces, SIZE)
        assert set(np.unique(near_second)) == {-1, 1} and set(np.unique(near_first)) == {-1, 0}
        assert set(np.unique(tie)) == {-1, 1}


def fine_tube() -> PreopModel:
    """A vessel-sized tube with ~3k faces (the simulator's vessel has 7k), triangles a few pixels across."""
    mesh = trimesh.creation.cylinder(radius=0.004, height=0.08, sections=48)
    mesh.apply_transform(trimesh.transformations.rotation_matrix(np.pi / 2, [0, 1, 0]))
    return PreopModel.from_arrays(mesh.subdivide().subdivide().vertices, mesh.subdivide().subdivide().faces,
                                  sample_points=100)


class TestModelPixels:
    @pytest.mark.parametrize("pose", [
        POSE,
        from_euler([30.0, 0.0, 10.0], [0.0, 0.0, 0.08]),
        from_euler([80.0, 40.0, -20.0], [0.01, 0.004, 0.05]),      # end-on: fronts overlap at the rim
        from_euler([5.0, -60.0, 0.0], [0.03, -0.01, 0.04]),       # partly outside the image
    ])
    def test_same_pixels_as_the_former_blend(self, pose):
        model = fine_tube()
        r = renderer(model)
        rng = np.random.default_rng(3)
        img = rng.integers(0, 256, (H, W, 3), dtype=np.uint8)
        colour = model_colour(FAR, FAR, r.cfg)
        drawn = 0
        for eye in ("left", "right"):
            T = r.T_rect_preop(pose, eye)
            expected, got = img.copy(), img.copy()
            ref.draw_model(r, expected, T, colour)
            r._draw_model(got, T, colour, eye)
            diff = np.abs(expected.astype(int) - got.astype(int))
            assert diff.max() == 0, f"{eye}: {np.count_nonzero(diff.max(axis=2))} pixels differ, max {diff.max()}"
            drawn += np.count_nonzero((expected != img).any(axis=2))
        assert drawn > 1000


def test_a_repeated_pose_reuses_its_fragments_with_the_same_pixels(monkeypatch):
    # ``safear serve`` presents every frame against the newest registration: consecutive frames share a pose.
    # The renderer keeps each eye's last fragments; a repeated pose draws the same pixels without rasterising,
    # another pose (or a colour change) draws what a fresh renderer draws.
    model = fine_tube()
    r = renderer(model)
    calls = []
    real = r._face_spans
    monkeypatch.setattr(r, "_face_spans", lambda *a, **k: calls.append(1) or real(*a, **k))
    other = from_euler([30.0, 0.0, 10.0], [0.0, 0.0, 0.08])
    img = np.random.default_rng(4).integers(0, 256, (H, W, 3), dtype=np.uint8)
    near = model_colour(InstrumentDistance(distance_m=0.002), FAR, r.cfg)
    for i, (pose, colour) in enumerate([(POSE, model_colour(FAR, FAR, r.cfg)), (POSE, near), (other, near), (POSE, near)]):
        for eye in ("left", "right"):
            T = r.T_rect_preop(pose, eye)
            got, expected = img.copy(), img.copy()
            r._draw_model(got, T, colour, eye)
            renderer(model)._draw_model(expected, T, colour, eye)
            np.testing.assert_array_equal(got, expected, err_msg=f"draw {i} {eye}")
            assert (got != img).any()
    assert len(calls) == 6  # draw 1 repeats draw 0's pose in both eyes: rasterised 3 times x 2 eyes, not 4 x 2
