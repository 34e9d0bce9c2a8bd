"""The wire format: the msgpack codec with HMAC, anti-replay and staleness checks, and the shared key.

The codec is pure; `keys` reads the key from a file or the environment for the shells.
"""
