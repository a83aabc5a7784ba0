-- The work queue of `treeon seed --queue postgres://…`: one row per tile of a seeding job.
-- Every worker enqueues the job's tiles (idempotent), then claims batches with
-- FOR UPDATE SKIP LOCKED under a lease: a claim older than the lease (its worker died) is
-- free again; a tile is marked done once its cache entries are stored.
CREATE TABLE seed_tiles (
    job        TEXT    NOT NULL,         -- the job id (hash of dataset, versions, area, zooms, formats) or --job
    z          BIGINT  NOT NULL,
    x          BIGINT  NOT NULL,
    y          BIGINT  NOT NULL,
    worker     TEXT,                     -- the worker holding or last holding the claim
    claimed_at BIGINT,                   -- unix seconds of the claim (NULL: never claimed)
    attempts   INTEGER NOT NULL DEFAULT 0, -- claims so far; past the job's limit the tile is failed
    done_at    BIGINT,                   -- unix seconds when finished (NULL: still to do)
    error      TEXT,                     -- the last failure, if any
    PRIMARY KEY (job, z, x, y)
);
CREATE INDEX seed_tiles_todo ON seed_tiles (job, z, y, x) WHERE done_at IS NULL;
