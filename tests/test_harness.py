"""The test suite's own helpers for real processes: reserved loopback ports."""

from __future__ import annotations

import asyncio
import socket

import pytest

from tests.flower_processes import reserve_port


def test_a_reserved_port_is_the_kernels_held_against_others_and_taken_by_the_server():
    ports = [reserve_port() for _ in range(3)]
    assert len(set(ports)) == 3 and all(0 < p < 65536 for p in ports)
    for port in ports:
        with socket.socket() as other, pytest.raises(OSError):  # held: no one else binds it meanwhile
            other.bind(("127.0.0.1", port))

    async def serve(port: int) -> bytes:  # a server as uvicorn (Flower's HTTP APIs) binds it: asyncio, SO_REUSEADDR
        async def answer(reader, writer) -> None:
            writer.write(b"taken")
            await writer.drain()
            writer.close()

        server = await asyncio.start_server(answer, "127.0.0.1", port)
        async with server:
            reader, writer = await asyncio.open_connection("127.0.0.1", port)
            reply = await reader.read()
            writer.close()
            return reply

    assert asyncio.run(serve(ports[0])) == b"taken"
