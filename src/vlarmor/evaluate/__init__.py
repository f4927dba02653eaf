"""Closed-loop evaluation: rollouts on vectorised environments, the episode ledger, FR."""

from vlarmor.evaluate.rollout import EvalConfig, evaluate, failure_rates

__all__ = ["EvalConfig", "evaluate", "failure_rates"]
