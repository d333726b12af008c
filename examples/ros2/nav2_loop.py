#!/usr/bin/env python3
"""The loop a ROS 2 / nav2 integrator writes around covplan, runnable here without ROS.

Each robot reports its pose; the pose becomes the nearest waypoint; whenever robots arrive, one
NextActions call decides for them (the others are in transit, committed to their goals); each chosen
waypoint becomes a NavigateToPose goal. Here the robots are simulated: they drive along the edges at
speeds spread 30 % either side of --speed m/s (so that they arrive at different times), and the goals are printed as the JSON of a nav2_msgs/action/NavigateToPose goal instead of
being sent to a nav2 action server. Only the Python standard library is used.

    python3 examples/ros2/nav2_loop.py --url http://127.0.0.1:8080 --site city --arrivals 50

Output: one JSON line per goal ({"robot", "waypoint", "goal"}), then one summary line ({"summary": ...}).
See the README, "ROS 2 and nav2", for which field maps to which ROS message.
"""

import argparse
import json
import math
import sys
import urllib.error
import urllib.request


def call(base, method, path, body=None, token=None):
    """One REST call; the service's JSON error body is raised as the exception's text."""
    data = None if body is None else json.dumps(body).encode()
    request = urllib.request.Request(base + path, data=data, method=method)
    request.add_header("Content-Type", "application/json")
    if token:
        request.add_header("Authorization", "Bearer " + token)
    try:
        with urllib.request.urlopen(request, timeout=30) as answer:
            return json.load(answer)
    except urllib.error.HTTPError as e:
        raise SystemExit(f"{method} {path}: {e.code} {e.read().decode(errors='replace')}")


def nearest_waypoint(waypoints, x, y):
    """The documented rule for a pose: the waypoint nearest in the map frame (ties: the lowest id)."""
    return min(waypoints.values(), key=lambda w: (math.hypot(w["x"] - x, w["y"] - y), w["id"]))["id"]


def goal_message(frm, to):
    """A NavigateToPose goal at waypoint `to`, facing away from `frm` (quaternion of a yaw about z)."""
    yaw = math.atan2(to["y"] - frm["y"], to["x"] - frm["x"]) if frm is not to else 0.0
    return {
        "pose": {
            "header": {"frame_id": "map"},
            "pose": {
                "position": {"x": to["x"], "y": to["y"], "z": 0.0},
                "orientation": {"x": 0.0, "y": 0.0, "z": math.sin(yaw / 2), "w": math.cos(yaw / 2)},
            },
        },
        "behavior_tree": "",
    }


def main():
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--url", default="http://127.0.0.1:8080")
    p.add_argument("--site", default="city", help="a site from GET /v1/sites")
    p.add_argument("--arrivals", type=int, default=50, help="stop after this many robot arrivals")
    p.add_argument("--speed", type=float, default=1.5, help="mean robot speed in m/s")
    p.add_argument("--wait", type=float, default=1.0, help="seconds a robot told to stay waits")
    p.add_argument("--token", default=None, help="the service's bearer token, if it has one")
    args = p.parse_args()

    # The map: in ROS, map_server's OccupancyGrid made into waypoints (covplan map, or serve --site-dir).
    site = call(args.url, "GET", "/v1/sites/" + args.site, token=args.token)
    waypoints = {int(w["id"]): {**w, "id": int(w["id"])} for w in site["waypoints"]}
    edges = [[int(e["a"]), int(e["b"])] for e in site["edges"]]
    interest = {i for i, w in waypoints.items() if w.get("interest")}
    # The robots: in ROS, each one's /amcl_pose (or the map -> base_link transform).
    poses = {int(r["id"]): (waypoints[int(r["waypoint"])]["x"], waypoints[int(r["waypoint"])]["y"]) for r in site["robots"]}
    at = {r: nearest_waypoint(waypoints, x, y) for r, (x, y) in poses.items()}
    # Each robot its own speed (fixed by its id), as real ones differ.
    speed = {r: args.speed * (0.7 + 0.6 * ((r * 0.6180339887) % 1.0)) for r in at}
    goal = {}  # robot -> (waypoint it left, waypoint it drives to, seconds left)
    visited = set(at.values())
    clock, arrivals, calls, arrived = 0.0, 0, 0, sorted(at)

    while arrivals < args.arrivals:
        # What the fleet knows now; robots on their way carry their commitment.
        snapshot = {
            "waypoints": [
                {"id": w["id"], "x": w["x"], "y": w["y"], "interest": w["id"] in interest and w["id"] not in visited}
                for w in waypoints.values()
            ],
            "edges": [{"a": a, "b": b} for a, b in edges],
            "robots": [
                # A robot told to stay, waiting to ask again, stands: only a move is a commitment.
                {"id": r, "waypoint": goal[r][0], "committedTo": goal[r][1]}
                if r in goal and goal[r][1] != goal[r][0]
                else {"id": r, "waypoint": at[r]}
                for r in sorted(at)
            ],
        }
        answer = call(args.url, "POST", "/v1/next-actions", {"snapshot": snapshot, "decideFor": arrived}, args.token)
        calls += 1
        for action in answer["actions"]:
            r, to = int(action["robot"]), int(action["nextWaypoint"])
            frm = waypoints[at[r]]
            travel = math.hypot(waypoints[to]["x"] - frm["x"], waypoints[to]["y"] - frm["y"]) / speed[r]
            goal[r] = (at[r], to, travel if to != at[r] else args.wait)
            # In ROS: send this to the robot's NavigateToPose action server.
            print(json.dumps({"robot": r, "waypoint": to, "goal": goal_message(frm, waypoints[to])}))
        # The next arrival (a NavigateToPose result); the others move on meanwhile.
        first = min(goal.values(), key=lambda g: g[2])[2]
        clock += first
        arrived = []
        for r in sorted(goal):
            left, to, remaining = goal[r]
            if remaining - first <= 1e-9:
                # Arrived: its reported pose snaps to the nearest waypoint, as a real one would.
                poses[r] = (waypoints[to]["x"], waypoints[to]["y"])
                at[r] = nearest_waypoint(waypoints, *poses[r])
                visited.add(at[r])
                del goal[r]
                arrived.append(r)
                arrivals += 1
            else:
                goal[r] = (left, to, remaining - first)
    covered = len(interest & visited)
    print(json.dumps({"summary": {"calls": calls, "arrivals": arrivals, "seconds": round(clock, 2),
                                  "interest": len(interest), "visited": covered}}))
    return 0


if __name__ == "__main__":
    sys.exit(main())
