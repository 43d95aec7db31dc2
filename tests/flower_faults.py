"""Test-only Flower mods around fdrl's real ClientApp: a client that raises, or whose loss becomes NaN, in a round.

``wrapped_client_app`` puts a Flower mod around the real simulation ClientApp (test_privacy's recording spy
uses it too); ``faulty_client_app`` is one such mod. Both are built inside functions so that Ray pickles the
handlers by value into its worker processes (where a monkeypatch of the test process would not reach). The
production ClientApp has no fault hooks.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping


def wrapped_client_app(mod: Callable):
    """fdrl's simulation ClientApp (its ``train`` and ``export`` handlers) behind the Flower mod ``mod``
    (``mod(message, context, call_next) -> Message``)."""
    from flwr.clientapp import ClientApp

    from fdrl.federation.flower.client_app import make_client_app

    inner = make_client_app(simulation=True)
    outer = ClientApp(mods=[mod])

    @outer.train()
    def train(message, context):
        return inner(message, context)

    @outer.query("export")
    def export(message, context):
        return inner(message, context)

    return outer


def faulty_client_app(fail_at: Mapping[str, int] | None = None, diverge_at: Mapping[str, int] | None = None):
    """fdrl's simulation ClientApp where client ``c`` raises in round ``fail_at[c]`` (an error reply), and
    its loss becomes NaN in round ``diverge_at[c]`` (through ``check_finite``, as local training checks it)."""
    from unittest import mock

    from fdrl.errors import check_finite
    from fdrl.federation.flower import client_app

    failures, divergences = dict(fail_at or {}), dict(diverge_at or {})

    def diverging_round(stack, members, data, global_params, round_number, config):
        check_finite(float("nan"), what="representation loss state_total", where="client 0, epoch 0", epoch=0)

    def inject(message, context, call_next):
        if message.metadata.message_type == "train":
            _, _, _, member, round_number = client_app.client_context(message, context, server_paths=True)
            if failures.get(member.client) == round_number:
                raise RuntimeError(f"injected failure of {member.client} in round {round_number}")
            if divergences.get(member.client) == round_number:
                with mock.patch.object(client_app, "client_round", diverging_round):
                    return call_next(message, context)
        return call_next(message, context)

    return wrapped_client_app(inject)
