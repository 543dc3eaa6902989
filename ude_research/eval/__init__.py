"""Evaluation: the paper's metrics, the motion-text evaluator, behaviour and feet checks."""
