"""Loading, pairing, normalisation and the patch sampler."""

import cv2
import numpy as np
import pytest
from PIL import Image

from pipeline.seg.data import PatchSampler, _aug, load_folder_pair, load_sim_export, normalise, read_image, read_mask
from .synth import synthetic_sample


class TestReading:
    def test_gif_tif_png_roundtrip(self, tmp_path):
        s = synthetic_sample(0)
        rgb = s.image[..., ::-1]
        Image.fromarray(rgb).save(tmp_path / "a.tif")
        Image.fromarray(s.mask.astype(np.uint8) * 255).save(tmp_path / "a_mask.gif")
        cv2.imwrite(str(tmp_path / "b.png"), s.image)
        assert np.array_equal(read_image(tmp_path / "a.tif"), s.image)
        assert np.array_equal(read_image(tmp_path / "b.png"), s.image)
        assert np.array_equal(read_mask(tmp_path / "a_mask.gif"), s.mask)

    def test_folder_pair_matches_by_number(self, tmp_path):
        for d in ("images", "manual", "fov"):
            (tmp_path / d).mkdir()
        for i in (21, 3):
            s = synthetic_sample(i)
            cv2.imwrite(str(tmp_path / "images" / f"{i:02d}_training.png"), s.image)
            cv2.imwrite(str(tmp_path / "manual" / f"{i:02d}_manual1.png"), s.mask.astype(np.uint8) * 255)
            cv2.imwrite(str(tmp_path / "fov" / f"{i:02d}_training_mask.png"), np.full(s.mask.shape, 255, np.uint8))
        out = load_folder_pair(tmp_path / "images", tmp_path / "manual", tmp_path / "fov")
        assert [o.name for o in out] == ["03_training", "21_training"]
        assert np.array_equal(out[1].mask, synthetic_sample(21).mask) and out[1].fov.all()

    def test_missing_mask_raises(self, tmp_path):
        (tmp_path / "i").mkdir(), (tmp_path / "m").mkdir()
        cv2.imwrite(str(tmp_path / "i" / "7.png"), synthetic_sample(0).image)
        with pytest.raises(FileNotFoundError, match="no mask"):
            load_folder_pair(tmp_path / "i", tmp_path / "m")

    def test_sim_export_folds(self, tmp_path):
        for g in ("video_1", "video_2"):
            for d in ("images", "masks"):
                (tmp_path / g / d).mkdir(parents=True)
            s = synthetic_sample(1)
            cv2.imwrite(str(tmp_path / g / "images" / "000000.png"), s.image)
            cv2.imwrite(str(tmp_path / g / "masks" / "000000.png"), s.mask.astype(np.uint8) * 255)
        out = load_sim_export(tmp_path)
        assert [o.group for o in out] == ["video_1", "video_2"]


class TestNormalise:
    def test_shapes_and_stats(self):
        s = synthetic_sample(0)
        x = normalise(s.image, "bgr_standardise")
        assert x.shape == (3, 64, 96) and x.dtype == np.float32
        assert np.allclose(x.mean(axis=(1, 2)), 0, atol=1e-4)
        g = normalise(s.image, "green_clahe", s.fov)
        assert g.shape == (1, 64, 96)

    def test_fast_path_equals_numpy_statistics(self):
        """Without a FOV the live path uses OpenCV's mean/std; it must equal numpy's population statistics
        (+1 grey level), channel by channel, which the FOV path computes."""
        rng = np.random.default_rng(3)
        img = rng.integers(0, 256, (37, 53, 3), dtype=np.uint8)
        fast = normalise(img, "bgr_standardise")
        x = img.astype(np.float64).transpose(2, 0, 1)
        ref = (x - x.mean(axis=(1, 2), keepdims=True)) / (x.std(axis=(1, 2), keepdims=True) + 1.0)
        np.testing.assert_allclose(fast, ref, atol=2e-5)
        np.testing.assert_allclose(fast, normalise(img, "bgr_standardise", np.ones((37, 53), bool)), atol=2e-5)
        flat = normalise(np.full((4, 5, 3), 77, np.uint8), "bgr_standardise")
        assert np.all(flat == 0)

    def test_exposure_invariance(self):
        s = synthetic_sample(0)
        dark = (s.image.astype(np.float32) * 0.6).astype(np.uint8)
        a, b = normalise(s.image, "bgr_standardise"), normalise(dark, "bgr_standardise")
        assert np.corrcoef(a.ravel(), b.ravel())[0, 1] > 0.99

    def test_rejects_bad_image(self):
        with pytest.raises(ValueError, match="uint8"):
            normalise(np.zeros((4, 4, 3), np.float32), "bgr_standardise")


class TestPatchSampler:
    def test_patch_content_and_bias(self):
        s = synthetic_sample(0)
        x = normalise(s.image, "bgr_standardise")
        sp = PatchSampler([x], [s.mask], [s.fov], patch=16, fg_fraction=1.0, seed=0)
        xs, ys, ws = sp.sample(32)
        assert xs.shape == (32, 3, 16, 16) and ys.shape == ws.shape == (32, 1, 16, 16)
        assert ys[:, 0, 7:9, 7:9].any(axis=(1, 2)).all()  # the centre (2x2 under flips/rotations) is vessel ...
        sp0 = PatchSampler([x], [s.mask], [s.fov], patch=16, fg_fraction=0.0, seed=0)
        assert sp0.sample(256)[1].mean() < ys.mean()  # ... and vessel-biased sampling sees more vessel

    def test_seeded(self):
        s = synthetic_sample(0)
        x = normalise(s.image, "bgr_standardise")
        a = PatchSampler([x], [s.mask], [s.fov], patch=16, seed=3).sample(4)[0]
        b = PatchSampler([x], [s.mask], [s.fov], patch=16, seed=3).sample(4)[0]
        assert np.array_equal(a, b)

    def test_dihedral_ops_are_distinct(self):
        a = np.arange(9).reshape(3, 3)
        outs = {_aug(a, k).tobytes() for k in range(8)}
        assert len(outs) == 8
