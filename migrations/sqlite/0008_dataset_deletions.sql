-- How many traces have been deleted from the dataset. A job is checked against its dataset
-- before it is queued; the transaction that queues it takes the dataset's row and refuses
-- the job when this has changed since (a trace deleted in between), so a queued job never
-- reads data it was not checked against.
ALTER TABLE datasets ADD COLUMN deletions INTEGER NOT NULL DEFAULT 0;
