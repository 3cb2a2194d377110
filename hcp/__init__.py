"""hcp — conformal prediction for imbalanced, hierarchical classification."""

__version__ = "0.1.0"
