-- A deleted dataset keeps its row as a tombstone (its traces and feedback are deleted), so the
-- jobs and policies that reference it keep their provenance; every read skips it.
ALTER TABLE datasets ADD COLUMN deleted_at INTEGER;
-- The hierarchy (HierarchySpec as JSON) the dataset's annotated uploads are replayed through;
-- NULL when none was given.
ALTER TABLE datasets ADD COLUMN hierarchy_json TEXT;
