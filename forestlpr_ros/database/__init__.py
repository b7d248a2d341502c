"""The place database: descriptors of past submaps, faiss search with recency exclusion."""

from forestlpr_ros.database.place_db import Match, PlaceDatabase
from forestlpr_ros.database.snapshot import FORMAT_VERSION

__all__ = ['FORMAT_VERSION', 'Match', 'PlaceDatabase']
