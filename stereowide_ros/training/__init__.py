"""Learning the weights: supervised training on patches (train.py), self-adaptation to unlabeled
frames (adapt.py) with its sources (adapt_source.py), pseudo-labels (pseudo_labels.py), the
ground-truth-free score (self_score.py) and the guard rules measured on it (guard.py); the step
loop, patch loss and resumable sampler state that both runs share (loop.py); their configs are
declared with pipeline/flags.py's ``flag``.

May import: ``model``, ``camera``, ``data``, ``pipeline``, ``evaluation``, ``bag`` (adaptation
reads recordings).  No rclpy node."""
