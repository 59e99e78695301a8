"""VBPCA honours scikit-learn's estimator contract: every check of ``parametrize_with_checks``.

None is expected to fail, so there is no ``expected_failed_checks``: a check that starts failing
must be fixed or listed there with its reason. One check, ``check_array_api_input`` (yielded by
recent releases such as 1.9, not by 1.6), skips itself unless SCIPY_ARRAY_API=1 was set before
scipy was imported, so a subprocess runs it with that set. The checks fit dozens of small data
sets, so small settings keep this fast; both starts are covered, the seeded random one included
(fit idempotence, pickling, sample-order invariance).
"""
from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import pytest
from sklearn.base import clone
from sklearn.utils.estimator_checks import (check_global_output_transform_pandas,
                                            check_global_set_output_transform_polars,
                                            check_set_output_transform,
                                            check_set_output_transform_pandas,
                                            check_set_output_transform_polars,
                                            check_transformer_get_feature_names_out,
                                            check_transformer_get_feature_names_out_pandas,
                                            parametrize_with_checks)

from training.object.vbpca import VBPCA

ESTIMATORS = [VBPCA(n_components=3, max_iter=20),
              VBPCA(n_components=2, max_iter=20, init="random", random_state=0)]


@parametrize_with_checks(ESTIMATORS)
def test_sklearn_estimator_checks(estimator, check):
    check(estimator)


# Transformer checks that parametrize_with_checks does not yield (scikit-learn runs them only on
# its own estimators): feature names must match transform's n_basis = n_components_ + 1 columns,
# and set_output must work. The polars ones skip themselves when polars is not installed. The
# set_output checks fit on an array and transform a DataFrame (and the reverse) on purpose, so
# validate_data's feature-name mismatch warnings are expected there.
@pytest.mark.filterwarnings("ignore:X has feature names, but VBPCA was fitted without")
@pytest.mark.filterwarnings("ignore:X does not have valid feature names, but VBPCA was fitted")
@pytest.mark.parametrize("check", [
    check_transformer_get_feature_names_out, check_transformer_get_feature_names_out_pandas,
    check_set_output_transform, check_set_output_transform_pandas,
    check_global_output_transform_pandas, check_set_output_transform_polars,
    check_global_set_output_transform_polars,
], ids=lambda check: check.__name__)
@pytest.mark.parametrize("estimator", ESTIMATORS, ids=repr)
def test_sklearn_transformer_output_checks(estimator, check):
    check(type(estimator).__name__, clone(estimator))


def test_sklearn_array_api_check_in_a_subprocess():
    """The check_array_api_input cases above skip unless SCIPY_ARRAY_API=1 was set before scipy
    was first imported; run exactly those in a fresh interpreter that has it."""
    env = {**os.environ, "SCIPY_ARRAY_API": "1"}
    proc = subprocess.run(
        [sys.executable, "-m", "pytest", __file__, "-q", "-rs", "-p", "no:cacheprovider",
         "-k", "test_sklearn_estimator_checks and check_array_api_input"],
        cwd=Path(__file__).resolve().parents[1], env=env, capture_output=True, text=True,
        timeout=300)
    out = proc.stdout + proc.stderr
    if proc.returncode == 5:  # nothing selected: this scikit-learn (e.g. 1.6) has no such case
        pytest.skip("this scikit-learn version yields no check_array_api_input")
    assert proc.returncode == 0, out
    assert f"{len(ESTIMATORS)} passed" in out and "skipped" not in out, out
