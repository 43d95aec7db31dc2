"""The federated rounds on Flower 1.42 (Message API), shaped like Flower's own apps: a thin layer over ours.

- ``client_app``: the ``ClientApp`` (one per SuperNode = one client). It turns the received records
  into arrays, calls ``fdrl.federation.client`` (the same local training the embedded runner calls)
  and replies with the shared arrays, the summary and the losses.
- ``server_app``: the ``ServerApp``. ``FdrlStrategy`` is Flower's ``FedAvg`` with our server round
  (``fdrl.federation.strategies``); ``serve`` runs every pretraining seed in turn.
- ``simulation``: both in Flower's simulation engine (Ray), one virtual SuperNode per client.
- ``messages``: what the messages carry (records <-> ``ClientReply`` and the other replies).

``[tool.flwr.app.components]`` in pyproject.toml names ``client_app:app`` and ``server_app:server_app``.
"""
