"""CC-ISAC topic contract: topics, QoS, frames, domain objects, conversions, MCAP schemas."""
