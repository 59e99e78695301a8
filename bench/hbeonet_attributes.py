"""How much of what the six mean ratings say survives HBEONet, per attribute (dev split only).

    python bench/hbeonet_attributes.py --store /work/stores/amt --run d9f0e33e1feee340 --class car

The grounding model can only use what its object input carries. This fits a ridge regression
(scikit-learn ``RidgeCV``) from the standardised BEO vector to the six mean ratings on training
objects and reports R^2 on *dev* objects for three inputs:

* ``true coefficients``: the projection of the object's voxels (the full-view input);
* ``HBEONet, one view``: HBEONet's prediction for one depth image (ridge fitted on its
  predictions for ``--views`` images of each training object, as partial-view training sees them);
* ``HBEONet, all views``: its predictions averaged over every stored view of the object (the
  multi-view switch at its most generous).

The gap between the first and the other two is information HBEONet does not recover from the
images; no grounding model downstream can win it back. The test split is never read.
"""
from __future__ import annotations

import argparse

import numpy as np


def ridge_r2(x_train: np.ndarray, y_train: np.ndarray, x_eval: np.ndarray,
             y_eval: np.ndarray) -> np.ndarray:
    """Per-column R^2 on (x_eval, y_eval) of a ridge fitted on the training rows (alpha by CV)."""
    from sklearn.linear_model import RidgeCV
    from sklearn.metrics import r2_score
    model = RidgeCV(alphas=np.logspace(-2, 4, 13)).fit(x_train, y_train)
    return r2_score(y_eval, model.predict(x_eval), multioutput="raw_values")


def main() -> None:
    from dataset import snapshot as snapshots
    from dataset.core.store import Store
    from training.runs import open_run
    from training.data import load_class

    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--store", default="store")
    p.add_argument("--run", default="latest", help="a run holding the class's beo and hbeonet")
    p.add_argument("--class", dest="cls", required=True)
    p.add_argument("--views", type=int, default=5, help="views per training object for the fit")
    args = p.parse_args()

    store = Store(args.store)
    run = open_run(store, args.run)
    manifest = run.manifest
    seed = int(manifest["config"].get("seed", 0))
    data = load_class(snapshots.load(manifest["snapshot"], store), args.cls, max_views=None)
    coeffs = run.coefficients(args.cls)
    predictions = run.predictions(args.cls)
    ratings = data.soft_labels()
    rated = np.isfinite(ratings).all(axis=1)
    train = data.objects_in("train")
    train = train[rated[train]]
    dev = data.objects_in("dev")
    dev = dev[rated[dev]]
    mean, std = coeffs[train].mean(axis=0), coeffs[train].std(axis=0) + 1e-8

    def z(x: np.ndarray) -> np.ndarray:
        return (x - mean) / std

    train_views = data.views_of("train", None, args.views, seed)
    train_views = train_views[rated[data.view_object[train_views]]]
    dev_views = data.views_of("dev", None, 1, seed + 1)
    dev_views = dev_views[rated[data.view_object[dev_views]]]
    all_dev = data.views_of("dev")
    sums = np.zeros((len(data.object_ids), coeffs.shape[1]))
    np.add.at(sums, data.view_object[all_dev], predictions[all_dev])
    counts = np.bincount(data.view_object[all_dev], minlength=len(sums))[:, None]
    averaged = sums[dev] / np.maximum(counts[dev], 1)

    hb_x, hb_y = z(predictions[train_views]), ratings[data.view_object[train_views]]
    rows = {
        "true coefficients": ridge_r2(z(coeffs[train]), ratings[train], z(coeffs[dev]),
                                      ratings[dev]),
        "HBEONet, one view": ridge_r2(hb_x, hb_y, z(predictions[dev_views]),
                                      ratings[data.view_object[dev_views]]),
        "HBEONet, all views": ridge_r2(hb_x, hb_y, z(averaged), ratings[dev]),
    }
    print(f"{args.cls}: ridge R^2 of the mean ratings on {len(dev)} dev objects "
          f"(run {manifest['run_id']}; fitted on {len(train)} training objects)")
    print("| input | " + " | ".join(data.attributes) + " | mean |")
    print("|---|" + "---|" * (len(data.attributes) + 1))
    for name, r2 in rows.items():
        print(f"| {name} | " + " | ".join(f"{v:.2f}" for v in r2) + f" | {r2.mean():.2f} |")


if __name__ == "__main__":
    main()
