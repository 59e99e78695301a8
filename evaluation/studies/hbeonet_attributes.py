"""Study `hbeonet-attributes`: how much of what the six mean ratings say survives HBEONet, per
attribute (dev split only).

    python -m evaluation --store STORE study hbeonet-attributes --run RUN --class car

The grounding model can only use what its object input carries. This fits a ridge regression
(scikit-learn ``RidgeCV``) from the standardised BEO vector to the six mean ratings on training
objects and reports R^2 on *dev* objects for three inputs:

* ``true coefficients``: the projection of the object's voxels (the full-view input);
* ``HBEONet, one view``: HBEONet's prediction for one depth image (ridge fitted on its
  predictions for ``--views`` images of each training object, as partial-view training sees them);
* ``HBEONet, all views``: its predictions averaged over every stored view of the object.

The gap between the first and the other two is information HBEONet does not recover from the
images; no grounding model downstream can win it back. The test split is never read.
"""
from __future__ import annotations

import numpy as np
import pandas as pd

from evaluation.studies.common import open_context, parser, print_table
from evaluation.studies.transfer_inputs import per_object_mean


def ridge_r2(x_train: np.ndarray, y_train: np.ndarray, x_eval: np.ndarray,
             y_eval: np.ndarray) -> np.ndarray:
    """Per-column R^2 on (x_eval, y_eval) of a ridge fitted on the training rows (alpha by CV)."""
    from sklearn.linear_model import RidgeCV
    from sklearn.metrics import r2_score
    model = RidgeCV(alphas=np.logspace(-2, 4, 13)).fit(x_train, y_train)
    return r2_score(y_eval, model.predict(x_eval), multioutput="raw_values")


def hbeonet_attributes(ctx, views: int = 5) -> pd.DataFrame:
    data, cls, seed = ctx.data, ctx.data.class_name, ctx.cfg.seed
    coeffs, predictions = ctx.run.coefficients(cls), ctx.run.predictions(cls)
    ratings = data.soft_labels()
    rated = np.isfinite(ratings).all(axis=1)
    train, dev = (o[rated[o]] for o in (data.objects_in("train"), data.objects_in("dev")))
    if len(train) < 2 or len(dev) < 2:
        raise ValueError(f"{cls}: need rated train and dev objects, got {len(train)} / {len(dev)}")
    mean, std = coeffs[train].mean(axis=0), coeffs[train].std(axis=0) + 1e-8

    def z(x: np.ndarray) -> np.ndarray:
        return (x - mean) / std

    def rated_views(split: str, n: int | None, s: int) -> np.ndarray:
        v = data.views_of(split, None, n or 0, s)
        return v[rated[data.view_object[v]]]

    train_views, dev_views, all_dev = (rated_views("train", views, seed),
                                       rated_views("dev", 1, seed + 1), rated_views("dev", None, 0))
    averaged = per_object_mean(predictions[all_dev], data.view_object[all_dev],
                               len(data.object_ids))[dev]
    hb_x, hb_y = z(predictions[train_views]), ratings[data.view_object[train_views]]
    rows = {
        "true coefficients": ridge_r2(z(coeffs[train]), ratings[train], z(coeffs[dev]),
                                      ratings[dev]),
        "HBEONet, one view": ridge_r2(hb_x, hb_y, z(predictions[dev_views]),
                                      ratings[data.view_object[dev_views]]),
        "HBEONet, all views": ridge_r2(hb_x, hb_y, z(averaged), ratings[dev]),
    }
    table = pd.DataFrame([{"input": k, **{a: f"{v:.2f}" for a, v in zip(data.attributes, r2)},
                           "mean": f"{r2.mean():.2f}"} for k, r2 in rows.items()])
    table.attrs.update(train=len(train), dev=len(dev))
    return table


def main(argv: list[str] | None = None, store=None) -> int:
    p = parser("hbeonet-attributes", __doc__, variant=None)
    p.add_argument("--views", type=int, default=5, help="views per training object for the fit")
    args = p.parse_args(argv)
    ctx = open_context(args, store)
    table = hbeonet_attributes(ctx, args.views)
    print_table(f"{args.cls}: ridge R^2 of the mean ratings on {table.attrs['dev']} dev objects "
                f"(run {ctx.run.run_id}; fitted on {table.attrs['train']} training objects)", table)
    return 0
