"""MQTT (CONTRACT §8): reports in from ``<prefix>/<site_id>/uwb|wifi``, fixes and zone events out."""
