"""Who may do what: API keys with scopes (ingest < read < admin), per site (CONTRACT §7)."""
