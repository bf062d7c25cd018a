"""Vehicle agent processes (one OS process per vehicle) over Zenoh."""
