"""The federated rounds on Flower 1.42 (Message API), a thin layer over ``fdrl.federation``: ``client_app``,
``server_app``, ``simulation`` (both in Flower's simulation engine) and ``messages`` (what the messages carry);
``[tool.flwr.app.components]`` in pyproject.toml names ``client_app:app`` and ``server_app:server_app``."""
