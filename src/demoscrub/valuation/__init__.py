"""Data valuation: what each training demonstration is worth to a policy, as pure functions."""

from demoscrub.valuation.knn_shapley import knn_shapley_values

__all__ = ["knn_shapley_values"]
