"""The choices of the learned room's options, once: models, compat modes, precisions, devices,
dataset qualities.

Training's config (:class:`ctrlbox.learned.train.TrainConfig`), the models' configs, the learned
controllers, the grid and the report read them from here; this module imports nothing, so any of
them may.
"""

KINDS = ("dt", "dlstm", "bc")  # the models (ctrlbox.learned.models)
COMPATS = ("paper", "release")  # correct models, or the released code's two defects
PRECISIONS = ("fp32", "bf16")
DEVICES = ("auto", "cpu", "cuda")
# a dataset's kind, as D4RL names them: a behaviour's rollouts, all of PPO's training data, or the
# random policy's rollouts (the floor of trajectory quality)
QUALITIES = ("expert", "replay", "random")


def default_quality(behavior: str) -> str:
    """The quality a dataset of ``behavior`` has unless it says otherwise: the random policy's
    rollouts are random data, every other behaviour's expert data."""
    return "random" if behavior == "random" else "expert"
