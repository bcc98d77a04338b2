"""Every third-party format and API lives here."""
