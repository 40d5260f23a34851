"""Dataset format, the paper's networks, user adaptation, meta-learning methods and evaluation."""
