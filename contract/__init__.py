"""The contract between the trainer and the server: wire types, Redis key names, the broker.

A leaf package: it imports none of the project's other packages, so both sides can import it.
"""
