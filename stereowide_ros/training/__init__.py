"""Learning the weights: supervised training on patches (train.py), self-adaptation to unlabeled
frames (adapt.py) with its sources (adapt_source.py), pseudo-labels (pseudo_labels.py) and the
ground-truth-free score that guards it (self_score.py); the step loop, patch loss and resumable
sampler state that both runs share (loop.py).

May import: ``model``, ``camera``, ``data``, ``pipeline``, ``evaluation``, ``bag`` (adaptation
reads recordings).  No rclpy node."""
