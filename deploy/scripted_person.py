"""A scripted person at the web labeler's page (labeler/src/web.rs).

It answers over the page's own API from what the page draws of a Nav2D
query, as a person looking at the two paths would, not from any reward: a
path is as good as where it ends and how near it comes to the goal (the
mean of its end's and its closest point's distance to the goal, which the
oracle's sum of rewards over every step is not). Like a person it misjudges:
each path's distance is seen with a relative error of `weber` (a normal
factor, as the eye reads lengths), pairs seen closer than `tie` are called
equal, and a share `skip` of queries is skipped at random ("cannot tell").
Seeded (`--seed`), so a run can be repeated. It stops when the page goes
away (the run ended).

    python3 deploy/scripted_person.py --url http://127.0.0.1:8765/ --goal 0.75 0.75
"""
import argparse
import json
import math
import random
import sys
import time
import urllib.error
import urllib.request


def main():
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--url", default="http://127.0.0.1:8765/", help="the page's address (with ?token=... if it has one)")
    p.add_argument("--goal", type=float, nargs=2, default=[0.75, 0.75], help="where the person wants the agent to be")
    p.add_argument("--tie", type=float, default=0.03, help="paths whose seen distances are closer than this are 'equal'")
    p.add_argument("--weber", type=float, default=0.1, help="relative error of each seen distance (the sd of a normal factor around 1)")
    p.add_argument("--skip", type=float, default=0.05, help="share of queries skipped at random")
    p.add_argument("--seed", type=int, default=0, help="seed of the person's errors")
    p.add_argument("--wait", type=float, default=600, help="seconds to wait for the page to come up")
    a = p.parse_args()
    if not (a.tie >= 0 and a.weber >= 0 and 0 <= a.skip <= 1):
        p.error(f"--tie {a.tie} and --weber {a.weber} must be >= 0, --skip {a.skip} in [0, 1]")
    rng = random.Random(a.seed)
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
            def seen_distance(seg):
                s = seg["states"]
                pts = [(s[i], s[i + 1]) for i in range(0, len(s), dim)]
                if not pts:
                    return math.inf
                d = [math.dist(pt, a.goal) for pt in pts]
                return 0.5 * (d[-1] + min(d)) * max(0.0, rng.gauss(1.0, a.weber))
            dl, dr = seen_distance(q["left"]), seen_distance(q["right"])
            if rng.random() < a.skip:
                answer = "skip"
            else:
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
