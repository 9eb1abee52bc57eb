"""policy: the learned follower policy (features, GIN + Transformer network, expert,
imitation + DAgger, MCTS, checkpoints, ONNX export, one inference interface)."""
