"""The paper's reported numbers, printed beside ours in every ``results.md``.

Source: UNISafe (CoRL 2025), appendix tables "Performance comparison of different uncertainty
quantification methods" (Dubins OOD-only), "Safety filter performance on the Dubins Car experiment
with expert trajectories" (obstacle) and "Dataset and failure classifier configurations for
ablations on the Dubins Car" (dataset size). Figures, not code: carried over as facts.
"""

# Dubins car, OOD-only bands (|y| > 0.6 never visited). Keys: our method names.
OOD_ONLY = {
    "total": {"fpr": 0.028, "recall": 0.888, "precision": 0.965, "f1": 0.926, "balanced_accuracy": 0.930, "safe_rate": 0.938},
    "ensemble_rssm": {"fpr": 0.024, "recall": 0.846, "precision": 0.969, "f1": 0.904, "balanced_accuracy": 0.911, "safe_rate": 0.925},
    "max_aleatoric": {"fpr": 0.119, "recall": 0.785, "precision": 0.854, "f1": 0.819, "balanced_accuracy": 0.834, "safe_rate": 0.790},
    "density_za": {"fpr": 0.123, "recall": 0.981, "precision": 0.876, "f1": 0.925, "balanced_accuracy": 0.929, "safe_rate": 0.769},
    "density_z": {"fpr": 0.438, "recall": 0.993, "precision": 0.799, "f1": 0.667, "balanced_accuracy": 0.778, "safe_rate": 0.640},
    "jrd_plus_0.3": {"fpr": 0.561, "recall": 0.987, "precision": 0.609, "f1": 0.753, "balanced_accuracy": 0.712, "safe_rate": None},
    "jrd_minus_0.3": {"fpr": 0.033, "recall": 0.852, "precision": 0.957, "f1": 0.902, "balanced_accuracy": 0.909, "safe_rate": None},
    "jrd": {"fpr": 0.049, "recall": 0.931, "precision": 0.944, "f1": 0.937, "balanced_accuracy": 0.941, "safe_rate": 0.967},
}

# Dubins car, disc obstacle, 1000 expert + 50 random trajectories.
OBSTACLE = {
    "latentsafe": {"fpr": 0.30, "precision": 0.92, "balanced_accuracy": 0.84, "safe_total": 0.98, "safe_challenging": 0.63},
    "unisafe": {"fpr": 0.05, "precision": 0.98, "balanced_accuracy": 0.94, "safe_total": 0.97, "safe_challenging": 0.82},
}

# Dataset-size ablation: 1000 expert + this many random trajectories.
ABLATION = {
    0: {"safe_pct": 100.0, "unsafe_pct": 0.0, "failure_pct": 0.0, "failure_classifier_acc": 0.82, "latentsafe_bacc": 0.50, "unisafe_bacc": 0.84},
    10: {"safe_pct": 99.4, "unsafe_pct": 0.6, "failure_pct": 0.4, "failure_classifier_acc": 0.90, "latentsafe_bacc": 0.79, "unisafe_bacc": 0.93},
    50: {"safe_pct": 98.5, "unsafe_pct": 1.5, "failure_pct": 1.1, "failure_classifier_acc": 0.91, "latentsafe_bacc": 0.84, "unisafe_bacc": 0.93},
    100: {"safe_pct": 97.5, "unsafe_pct": 2.5, "failure_pct": 1.9, "failure_classifier_acc": 0.89, "latentsafe_bacc": 0.75, "unisafe_bacc": 0.92},
    500: {"safe_pct": 91.1, "unsafe_pct": 8.9, "failure_pct": 6.7, "failure_classifier_acc": 0.96, "latentsafe_bacc": 0.97, "unisafe_bacc": 0.97},
    1000: {"safe_pct": 85.0, "unsafe_pct": 15.0, "failure_pct": 11.3, "failure_classifier_acc": 0.97, "latentsafe_bacc": 0.97, "unisafe_bacc": 0.97},
}
