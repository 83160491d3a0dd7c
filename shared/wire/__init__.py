"""The wire: the only part of the library that touches Zenoh.

    codec    envelope + array encoding, message kinds and their required fields
    keys     every key expression of one robot
    config   the one Zenoh config builder
    node     ServiceNode (session + liveliness + checked pub/sub/query) and process helpers
    mapwire  map summaries, chunked map transfer, map sources

May import: numpy, msgpack, zenoh, `shared.params`, `shared.maps`.
"""
