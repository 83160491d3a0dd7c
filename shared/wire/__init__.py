"""The wire: the only part of the library that touches Zenoh.

    codec    envelope + array encoding, message kinds and their required fields
    keys     every key expression of one robot
    config   the one Zenoh config builder
    node     ServiceNode (session + liveliness + checked pub/sub/query) and process helpers
    mapwire  chunked map transfer, region bodies, fetch_map (the map itself: shared.maps)

May import: numpy, msgpack, zenoh, `shared.params`, `shared.maps`.
"""
