# torchrl MultiSyncCollector; trials split across workers, seeds per worker derived from (seed, loop).
name: multi
workers: 2
