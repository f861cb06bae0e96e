"""A scripted person at the web labeler's page (labeler/src/web.rs).

It answers over the page's own API what a person looking at the Nav2D
drawings would: the path that stays nearer the goal is better (the mean
distance of its states to the goal), equal when the two are within `tie`.
It stops when the page goes away (the run ended).

    python3 deploy/scripted_person.py --url http://127.0.0.1:8765/ --goal 0.75 0.75
"""
import argparse
import json
import math
import sys
import time
import urllib.error
import urllib.request


def main():
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--url", default="http://127.0.0.1:8765/", help="the page's address (with ?token=... if it has one)")
    p.add_argument("--goal", type=float, nargs=2, default=[0.75, 0.75], help="where the person wants the agent to be")
    p.add_argument("--tie", type=float, default=0.01, help="mean distances closer than this are 'equal'")
    p.add_argument("--wait", type=float, default=600, help="seconds to wait for the page to come up")
    a = p.parse_args()
    base, _, query = a.url.partition("?")
    base = base.rstrip("/")
    suffix = f"?{query}" if query else ""

    def call(path, body=None):
        req = urllib.request.Request(base + path + suffix, data=None if body is None else json.dumps(body).encode(), headers={"Content-Type": "application/json"})
        with urllib.request.urlopen(req, timeout=30) as r:
            return json.loads(r.read())

    start, answered, reported, seen_page = time.time(), 0, 0, False
    while True:
        try:
            state = call("/api/state")
            seen_page = True
        except (urllib.error.URLError, ConnectionError, OSError) as e:
            if seen_page or time.time() - start > a.wait:
                print(f"scripted person: the page is gone ({e}); {answered} answers given", file=sys.stderr)
                return
            time.sleep(1)
            continue
        dim = state["env"]["state_dim"]
        for q in state["pending"]:
            def mean_distance(seg):
                s = seg["states"]
                pts = [(s[i], s[i + 1]) for i in range(0, len(s), dim)]
                return sum(math.dist(pt, a.goal) for pt in pts) / max(len(pts), 1)
            dl, dr = mean_distance(q["left"]), mean_distance(q["right"])
            answer = "equal" if abs(dl - dr) < a.tie else ("left" if dl < dr else "right")
            try:
                call("/api/answer", {"query": q["id"], "answer": answer})
                answered += 1
            except urllib.error.HTTPError as e:
                print(f"scripted person: query {q['id']}: {e.code} {e.read().decode()}", file=sys.stderr)
        if answered // 128 > reported // 128:
            print(f"scripted person: {answered} answers given", file=sys.stderr)
            reported = answered
        time.sleep(0.5)


main()
