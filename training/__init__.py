"""Training: PPO with the paper's network on the simulator, ONNX export, evaluation."""
