"""Learning: the GPT with its two heads (`model`), checkpoints that carry their configuration
(`checkpoint`), and one training loop for pretraining, fine-tuning and training from scratch (`train`)."""
