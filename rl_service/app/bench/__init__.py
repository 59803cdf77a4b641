"""Performance benchmarks behind ``navrl bench ...``; each returns a JSON-ready dict."""
