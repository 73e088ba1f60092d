"""Atlas-based skull stripping: the template brain mask brought onto the subject."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from monai.data import MetaTensor
from test_transforms_alignment import SRC_AFF, SRC_SHAPE, TPL_AFF, TPL_SHAPE, known_affine
from test_transforms_phantom import brain_indicator, centered_affine, dice, head_phantom, sample

from monai_igg.transforms import DEFAULT_ALIGN_META_KEY, AffineAlign, AtlasSkullStrip, AtlasSkullStripd


def _mt(arr, aff, **meta):
    return MetaTensor(torch.from_numpy(np.asarray(arr, np.float32))[None], affine=torch.tensor(aff), meta=meta)


@pytest.fixture(scope="module")
def subject():
    m_inv = np.linalg.inv(known_affine(3))
    tpl = _mt(sample(head_phantom, TPL_SHAPE, TPL_AFF), TPL_AFF)
    tpl_mask = _mt(sample(brain_indicator, TPL_SHAPE, TPL_AFF) > 0.5, TPL_AFF)
    img = _mt(sample(head_phantom, SRC_SHAPE, SRC_AFF, world_map=m_inv), SRC_AFF, filename_or_obj="s.nii")
    truth = sample(brain_indicator, SRC_SHAPE, SRC_AFF, world_map=m_inv) > 0.5
    return tpl, tpl_mask, img, truth


def test_mask_registered_onto_subject_space_reaches_dice_0_9(subject):
    tpl, tpl_mask, img, truth = subject
    strip = AtlasSkullStrip(tpl_mask, template=tpl)
    mask = strip.compute_mask(img)
    assert mask.shape == img.shape
    np.testing.assert_allclose(mask.affine.numpy(), SRC_AFF)
    d = dice(mask.numpy()[0], truth)
    assert d >= 0.9, f"Dice {d:.3f}"
    out = strip.apply_mask(img, mask)
    arr, src = out.numpy()[0], img.numpy()[0]
    inside = mask.numpy()[0] > 0
    np.testing.assert_array_equal(arr[inside], src[inside])
    assert np.all(arr[~inside] == 0.0)
    # scalp and skull are removed: the brightest non-brain tissue is gone
    assert src[~inside].max() > 0.4 and arr[~inside].max() == 0.0
    # the one-call form estimates, maps and applies in one go
    assert dice(strip(img).numpy()[0] != 0, truth) >= 0.9


def test_stored_alignment_gives_the_same_mask_without_registering_again(subject):
    tpl, tpl_mask, img, truth = subject
    aligned_meta = AffineAlign(tpl, resample=False)(img)  # subject space, estimate in metadata
    assert aligned_meta.meta[DEFAULT_ALIGN_META_KEY]["output_space"] == "source"
    mask = AtlasSkullStrip(tpl_mask).compute_mask(aligned_meta)  # no template: must use the metadata
    assert dice(mask.numpy()[0], truth) >= 0.9


def test_in_template_space_the_mask_is_applied_directly(subject):
    tpl, tpl_mask, img, _ = subject
    aligned = AffineAlign(tpl)(img)
    out = AtlasSkullStripd(["source"], tpl_mask, mask_key="brain_mask")({"source": aligned})
    np.testing.assert_array_equal(out["brain_mask"].numpy(), tpl_mask.numpy())
    # a template-space image on another grid (half resolution) gets the mask through world coordinates
    coarse_aff = centered_affine((16, 16, 16), (3.0, 3.0, 3.0))
    coarse = _mt(sample(head_phantom, (16, 16, 16), coarse_aff), coarse_aff)
    m = AtlasSkullStrip(tpl_mask, space="template").compute_mask(coarse)
    expected = sample(brain_indicator, (16, 16, 16), coarse_aff) > 0.5
    assert dice(m.numpy()[0], expected) > 0.9


def test_ref_key_shares_one_mask_and_2d_works():
    aff = centered_affine((40, 40), (1.25, 1.25))
    tpl_mask = _mt(sample(brain_indicator, (40, 40), aff) > 0.5, aff)
    img = _mt(sample(head_phantom, (40, 40), aff), aff)
    out = AtlasSkullStripd(["a", "b"], tpl_mask, ref_key="a", mask_key="m")({"a": img, "b": img.clone() * 2})
    np.testing.assert_array_equal(out["m"].numpy(), tpl_mask.numpy())
    np.testing.assert_allclose(out["b"].numpy(), 2 * out["a"].numpy())


def test_errors(subject):
    _, tpl_mask, img, _ = subject
    with pytest.raises(ValueError, match="space='source' needs"):
        AtlasSkullStrip(tpl_mask, space="source").compute_mask(img)
    with pytest.raises(ValueError, match="spatial dims"):
        AtlasSkullStrip(tpl_mask).compute_mask(MetaTensor(torch.rand(1, 8, 8)))
    with pytest.raises(ValueError, match="space must be"):
        AtlasSkullStrip(tpl_mask, space="mni")
