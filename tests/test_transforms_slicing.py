"""2D slice extraction keeps a correct affine and one index for all keys."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from monai.data import MetaTensor
from monai.data.utils import affine_to_spacing, to_affine_nd
from test_transforms_phantom import centered_affine, rotation

from monai_igg.transforms import SLICE_META_KEY, ExtractSlice, ExtractSliced

AFF = centered_affine((10, 12, 14), (1.2, 1.5, 2.5), rot=rotation("z", 30) @ rotation("y", 10), center=(3, -4, 5))


def _vol():
    arr = torch.arange(2 * 10 * 12 * 14, dtype=torch.float32).reshape(2, 10, 12, 14)
    return MetaTensor(arr, affine=torch.tensor(AFF), meta={"filename_or_obj": "v.nii.gz"})


@pytest.mark.parametrize("axis", [0, 1, 2, -1])
def test_slice_affine_places_every_pixel_at_its_world_position(axis):
    vol = _vol()
    out = ExtractSlice(axis=axis, index=3)(vol)
    a = axis % 3
    kept = [d for d in range(3) if d != a]
    assert out.shape == (2, *[vol.shape[1 + d] for d in kept])
    np.testing.assert_array_equal(out.numpy(), np.take(vol.numpy(), 3, axis=1 + a))
    rng = np.random.default_rng(0)
    for _ in range(5):
        ij = [rng.integers(0, out.shape[1]), rng.integers(0, out.shape[2])]
        ijk = np.zeros(3)
        ijk[kept[0]], ijk[kept[1]], ijk[a] = ij[0], ij[1], 3
        np.testing.assert_allclose(out.affine.numpy() @ [ij[0], ij[1], 0, 1], AFF @ np.r_[ijk, 1], atol=1e-9)
    assert out.meta[SLICE_META_KEY] == {"axis": a, "index": 3}
    assert out.meta["filename_or_obj"] == "v.nii.gz"


def test_axial_slice_of_ras_volume_has_exact_2d_affine():
    aff3 = centered_affine((8, 8, 8), (1.0, 2.0, 3.0))
    out = ExtractSlice(axis=2, index=5)(MetaTensor(torch.rand(1, 8, 8, 8), affine=torch.tensor(aff3)))
    aff2 = to_affine_nd(2, out.affine.numpy())
    np.testing.assert_allclose(affine_to_spacing(aff2, 2), [1.0, 2.0])
    np.testing.assert_allclose(aff2[:2, 2], aff3[:2, 3])
    assert out.affine[2, 3].item() == pytest.approx(aff3[2, 3] + 5 * 3.0)


def test_center_uses_mask_centre_of_mass_and_dict_shares_the_index():
    vol = MetaTensor(torch.rand(1, 10, 12, 14), affine=torch.tensor(AFF))
    mask = torch.zeros(1, 10, 12, 14)
    mask[0, 2:5, 3:9, 9:12] = 1  # centre of mass along axis 2 at 10
    assert ExtractSlice(axis=2, index="center").resolve_index(vol, mask) == 10
    assert ExtractSlice(axis=2, index="center").resolve_index(vol) == 7
    assert ExtractSlice(axis=0, index=-1).resolve_index(vol) == 9
    weights = torch.zeros(1, 10, 12, 14)
    weights[0, 6] = 5.0
    assert ExtractSlice(axis=0, index="mass").resolve_index(weights) == 6
    data = {"source": vol, "target": vol * 2, "brain_mask": MetaTensor(mask, affine=torch.tensor(AFF))}
    out = ExtractSliced(["source", "target", "brain_mask"], axis=2, index="center", mask_key="brain_mask")(data)
    for k in ("source", "target", "brain_mask"):
        assert out[k].shape == (1, 10, 12) and out[k].meta[SLICE_META_KEY]["index"] == 10
    np.testing.assert_allclose(out["target"].numpy(), 2 * out["source"].numpy())


def test_errors():
    vol = _vol()
    with pytest.raises(ValueError, match="out of range"):
        ExtractSlice(axis=2, index=14)(vol)
    with pytest.raises(ValueError, match=r"\(C, H, W, D\)"):
        ExtractSlice()(torch.rand(1, 8, 8))
    with pytest.raises(ValueError, match="index must be"):
        ExtractSlice(index="middle")
    with pytest.raises(ValueError, match="all zero"):
        ExtractSlice(index="center").resolve_index(vol, torch.zeros(1, 10, 12, 14))
    with pytest.raises(ValueError, match="would not correspond"):
        ExtractSliced(["a", "b"])({"a": vol, "b": torch.rand(2, 10, 12, 13)})
