"""fdrl: Federated Dynamics Representation Learning (F-DRL) for robust multi-task RL on MetaWorld."""

__version__ = "0.1.0"
