"""The network shim: Zenoh router, topology enforcement, link models."""
