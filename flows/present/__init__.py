"""Presentation: the command line, the HTML report, the paper's tables, exports, the
persistent Prefect server, the deployment and the end-of-run notification
(docs/ARCHITECTURE.md "Layers").

The top layer: these modules call the flows below them (flows.reconstruct, flows.runs,
flows.config, ...) and read artifacts through the store; nothing below imports them.
"""
