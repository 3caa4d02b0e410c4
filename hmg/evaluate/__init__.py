"""Evaluation: motion completion in MuJoCo (`rollout`), its records on disk (`records`), the metrics
(`metrics`) and rendering (`render`)."""
