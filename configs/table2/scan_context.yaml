# Table II reference row, not a paper row: Scan Context (Kim & Kim, IROS 2018), training-free, so no offline
# model, no stream and no memory; each environment is evaluated once (settings: methods.scan_context).
method: {name: scan_context}
