"""The crowdsourcing web service (FastAPI): annotator and admin APIs. Never imports torch.

Built in issue 3; this package is the place for it in the layout of docs/architecture.md.
"""
