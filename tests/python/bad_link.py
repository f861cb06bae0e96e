"""A bad link between two hosts of a test: a TCP proxy that delays, throttles,
stalls and once resets what it carries (this VM's kernel has no netem).

    python3 bad_link.py LISTEN_HOST:PORT TARGET_HOST:PORT DELAY_MS JITTER_MS \
        BYTES_PER_S STALL_EVERY_S STALL_S RESET_AT_S

Every connection accepted on LISTEN is joined to one to TARGET. Each chunk
read in either direction is delivered DELAY_MS +- JITTER_MS later (in order),
at most BYTES_PER_S a second per direction; for STALL_S seconds of every
STALL_EVERY_S nothing is delivered; RESET_AT_S seconds after the start every
connection open is aborted (a reset), once. What it does goes to stdout, a
line each: "listening", "connection", "stall", "reset".
"""
import asyncio
import random
import sys
import time


def say(*words):
    print(*words, flush=True)


class Link:
    def __init__(self, delay, jitter, rate, stall_every, stall):
        self.delay, self.jitter, self.rate = delay, jitter, rate
        self.stall_every, self.stall = stall_every, stall
        self.start = time.monotonic()
        self.writers = []

    def stalled_for(self):
        """Seconds left of the stall now under way, or 0."""
        t = (time.monotonic() - self.start) % self.stall_every
        return max(0.0, self.stall - t)

    async def pump(self, reader, writer):
        queue = asyncio.Queue()

        async def read():
            last = 0.0
            while True:
                data = await reader.read(65536)
                due = max(last, time.monotonic() + (self.delay + random.uniform(-self.jitter, self.jitter)) / 1000)
                last = due
                await queue.put((due, data))
                if not data:
                    return

        async def write():
            while True:
                due, data = await queue.get()
                await asyncio.sleep(max(0.0, due - time.monotonic()))
                while (left := self.stalled_for()) > 0:
                    await asyncio.sleep(left)
                if not data:
                    writer.close()
                    return
                writer.write(data)
                await writer.drain()
                await asyncio.sleep(len(data) / self.rate)

        await asyncio.gather(read(), write())

    async def serve(self, reader, writer, target):
        host, port = target
        try:
            up_reader, up_writer = await asyncio.open_connection(host, port)
        except OSError as e:
            say("target refused:", e)
            writer.close()
            return
        say("connection")
        self.writers += [writer, up_writer]
        try:
            await asyncio.gather(self.pump(reader, up_writer), self.pump(up_reader, writer))
        except (ConnectionError, OSError):
            pass
        finally:
            for w in (writer, up_writer):
                w.close()


async def main():
    (lhost, lport), (thost, tport) = [(a.rsplit(":", 1)[0], int(a.rsplit(":", 1)[1])) for a in sys.argv[1:3]]
    delay, jitter, rate, stall_every, stall, reset_at = map(float, sys.argv[3:9])
    link = Link(delay, jitter, rate, stall_every, stall)
    server = await asyncio.start_server(lambda r, w: link.serve(r, w, (thost, tport)), lhost, lport)
    say("listening")

    async def stalls():
        while True:
            await asyncio.sleep(stall_every - (time.monotonic() - link.start) % stall_every)
            say("stall")

    async def reset():
        await asyncio.sleep(reset_at)
        say("reset", len(link.writers) // 2)
        for w in link.writers:
            w.transport.abort()
        link.writers.clear()

    async with server:
        await asyncio.gather(server.serve_forever(), stalls(), reset())


asyncio.run(main())
