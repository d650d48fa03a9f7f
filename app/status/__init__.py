"""A site's live status for operators: anchors heard, ingestion and fix rates, clients, models."""
