# The log on the console only: for apps that write no run directory (dbmm-filter; its log= key
# adds a file beside the output when asked). Hydra's default logging also writes <run dir>/<job>.log.
version: 1
formatters:
  simple:
    format: '[%(asctime)s][%(name)s][%(levelname)s] - %(message)s'
handlers:
  console:
    class: logging.StreamHandler
    formatter: simple
    stream: ext://sys.stdout
root:
  level: INFO
  handlers: [console]

disable_existing_loggers: false
