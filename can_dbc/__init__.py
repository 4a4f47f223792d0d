"""The vehicle CAN database and its codec: counters, checksums, staleness."""
