"""The `splatpilot` command line (operator CLI), one module per concern:

- `main`: the argument parser and the dispatch of every subcommand (the console script's entry);
- `paths`: where things are on disk (the checkout, the default graph, the `up` and demo log dirs);
- `client`: where the gateway is (flags, environment, the `up` state file) and its HTTP requests;
- `scene_args`: the map arguments shared by demo, up and navigate (--scene / --ply --scale --translate),
  the scene they load and the start and goal derived from it;
- `recording`: where the graph's recorder writes, and `splatpilot record`;
- `operator`: up, down, goal, cancel, params, status, bench;
- `demo`: `splatpilot demo`, through the services or in-process;
- `scene_cmd`: `splatpilot scene inspect | generate`;
- `navigate`: `splatpilot navigate`, the library loop in-process.

Imports run one way: main -> (operator, demo, recording, scene_cmd, navigate) -> (client, scene_args)
-> paths; nothing here imports main.
"""
