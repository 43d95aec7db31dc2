"""Test-only faults for fdrl's Flower ClientApp: a client that raises, or whose loss becomes NaN, in a round.

``faulty_client_app`` wraps the real ``simulation_app`` in a Flower mod, built inside a function so that
Ray pickles the handlers by value into its worker processes (where a monkeypatch of the test process
would not reach). The production ClientApp has no fault hooks.
"""

from __future__ import annotations

from collections.abc import Mapping


def faulty_client_app(fail_at: Mapping[str, int] | None = None, diverge_at: Mapping[str, int] | None = None):
    """fdrl's simulation ClientApp where client ``c`` raises in round ``fail_at[c]`` (an error reply), and
    its loss becomes NaN in round ``diverge_at[c]`` (through ``check_finite``, as local training checks it)."""
    from unittest import mock

    from flwr.clientapp import ClientApp

    from fdrl.errors import check_finite
    from fdrl.federation.flower import client_app

    failures, divergences = dict(fail_at or {}), dict(diverge_at or {})
    inner = client_app.make_client_app(simulation=True)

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

    outer = ClientApp(mods=[inject])

    @outer.train()
    def train(message, context):
        return inner(message, context)

    @outer.query("export")
    def export(message, context):
        return inner(message, context)

    return outer
