-- Continuous actions (issue 18): the values of a trace's continuous steps, little-endian f32s
-- packed step after step (each continuous step its action's dim values, the other steps none);
-- NULL when no step of the trace takes a continuous action.
ALTER TABLE traces ADD COLUMN vals BLOB;
