"""hmg: pretrain a GPT on humanoid observations, fine-tune it on actions, and evaluate it in MuJoCo."""
__version__ = "0.1.0"
