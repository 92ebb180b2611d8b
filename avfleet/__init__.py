"""avfleet: decentralised attention-policy control of AVs on Flow's merge benchmark."""

__version__ = "0.1.0"
