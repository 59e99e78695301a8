"""Known answers for the baselines' scoring functions."""
import numpy as np

from evaluation import baselines


def test_label_fit_of_binary_labels_is_the_bernoulli_log_likelihood():
    p = np.array([[0.9, 0.2]])
    labels = np.array([[[1, 0], [0, 1], [1, np.nan]]], dtype=float)
    fit = baselines.label_fit(p, labels)
    expected = [np.log(0.9) + np.log(0.8), np.log(0.1) + np.log(0.2), np.log(0.9)]
    np.testing.assert_allclose(fit[0], expected)


def test_label_fit_of_soft_labels_separates_what_binary_labels_tie():
    p = np.array([[0.8]])
    # mean ratings 4.0 and 3.4 both binarize to 1; rescaled to [0, 1] they are 0.75 and 0.6
    soft = np.array([[[0.75], [0.6]]])
    fit = baselines.label_fit(p, soft)
    np.testing.assert_allclose(fit[0], [0.75 * np.log(0.8) + 0.25 * np.log(0.2),
                                        0.6 * np.log(0.8) + 0.4 * np.log(0.2)])
    assert fit[0, 0] > fit[0, 1]
    assert baselines.label_fit(p, np.array([[[1.0], [1.0]]]))[0].tolist() == [np.log(0.8)] * 2


def test_attribute_agreement_is_the_probability_both_sides_agree():
    p_text = np.array([[0.9]])
    p_obj = np.array([[[0.8], [0.1]]])
    np.testing.assert_allclose(baselines.attribute_agreement(p_text, p_obj)[0],
                               np.log([0.9 * 0.8 + 0.1 * 0.2, 0.9 * 0.1 + 0.1 * 0.9]))
