"""The serving core: networks, normalization, user adaptation, checkpoints, the Python API and the
folded predictor. It imports torch and numpy (and safetensors), nothing else of ours."""
