"""The covariates have one owner (networks.covariates): the datasets, the bundles and the model agree."""

from __future__ import annotations

import math

import pytest
import torch

from monai_igg.data.dataset import covariate_names, encode_covariates
from monai_igg.engines import inference
from monai_igg.networks import text
from monai_igg.networks.covariates import (
    DEFAULT_COVARIATES,
    CovariateEmbedding,
    covariate_keys,
    covariate_specs,
    covariates_to_tensor,
)


def test_keys_per_task_come_from_the_specs():
    assert covariate_keys("brain") == ("interval_years", "age", "sex", "diagnosis")
    assert covariate_keys("plant") == ("interval_hours",)
    assert inference._COVARIATE_KEYS == {"brain": covariate_keys("brain"), "plant": covariate_keys("plant")}
    # earlier import path still names the same objects
    assert text.DEFAULT_COVARIATES is DEFAULT_COVARIATES and text.CovariateEmbedding is CovariateEmbedding
    with pytest.raises(ValueError, match="'brain', 'plant'"):
        covariate_specs("liver")


@pytest.mark.parametrize("task,entry", [
    ("brain", {"interval_years": 3.0, "age": 62.0, "sex": "M", "diagnosis": "AD"}),
    ("plant", {"interval_hours": 36.0}),
])
def test_dataset_vector_uses_the_model_normalisation(task, entry):
    """The dataset's continuous entries are the ``u = (x - center) / scale`` that the tokens embed."""
    vec = encode_covariates(entry, task=task)
    names = covariate_names(task)
    assert vec.shape == (len(names),)
    for spec in covariate_specs(task):
        if spec.kind == "continuous":
            assert float(vec[names.index(spec.name)]) == pytest.approx((entry[spec.name] - spec.center) / spec.scale)
        else:
            hot = [float(vec[names.index(f"{spec.name}_{c}")]) for c in spec.categories]
            assert hot == [1.0 if c == entry[spec.name] else 0.0 for c in spec.categories]
    # the embedding reads the same specs: one token per covariate, and the tensor form keeps raw values
    emb = CovariateEmbedding(covariate_specs(task), embed_dim=8)
    assert emb(entry, batch_size=1).shape == (1, len(covariate_keys(task)), 8)
    raw = covariates_to_tensor(covariate_specs(task), entry, 1)
    assert float(raw[0, 0]) == pytest.approx(entry[covariate_keys(task)[0]])


def test_missing_values_and_unknown_labels():
    vec = encode_covariates({"interval_years": 1.0, "age": None, "sex": "F", "diagnosis": "CN"})
    names = covariate_names()
    assert math.isnan(float(vec[names.index("age")]))
    assert torch.equal(vec[names.index("sex_F")], torch.tensor(1.0))
    with pytest.raises(ValueError, match=r"allowed labels are \['CN', 'MCI', 'AD'\]"):
        encode_covariates({"interval_years": 1.0, "age": 70.0, "sex": "M", "diagnosis": "FTD"})
    # a datalist's own diagnosis vocabulary replaces the default categories
    vec = encode_covariates({"interval_years": 1.0, "age": 70.0, "sex": "M", "diagnosis": "FTD"},
                            diagnosis_labels=("CN", "FTD"))
    assert covariate_names(diagnosis_labels=("CN", "FTD"))[-2:] == ["diagnosis_CN", "diagnosis_FTD"]
    assert vec[-2:].tolist() == [0.0, 1.0]
