"""ctrlbox.learned: learned policies: datasets (Minari) and their collection by classical and PPO
experts, the Decision Transformer, Decision LSTM and BC models (``models/``), training (one cell
or a packed ensemble), checkpoints, ONNX export, the controller adapter that runs them in the
loop, and the shipped pretrained policies.

Installed as ``ctrlbox.learned``; the core never imports it."""
