"""One router per resource: ``extract`` (/extract, /extract/batch), ``match`` (/match), ``health`` (/healthz,
/readyz, /info, /metrics)."""
