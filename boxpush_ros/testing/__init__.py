"""Test support shipped with the package (tests and bench/ use it; no node needs it).

``team_bag.record_team_bag`` builds a rosbag2 bag of a whole team run without DDS.
It sits above every layer it uses (core, team, nodes' message builders, bag), so no
lower layer imports it.
"""
