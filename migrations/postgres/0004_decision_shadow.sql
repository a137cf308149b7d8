-- A shadow model's distribution beside the live one (docs/design.md §6.4): the shadow's version and its ten
-- probabilities in action order, NULL when no shadow scored the state.
ALTER TABLE decisions ADD COLUMN shadow_model_version TEXT;
ALTER TABLE decisions ADD COLUMN s0 REAL;
ALTER TABLE decisions ADD COLUMN s1 REAL;
ALTER TABLE decisions ADD COLUMN s2 REAL;
ALTER TABLE decisions ADD COLUMN s3 REAL;
ALTER TABLE decisions ADD COLUMN s4 REAL;
ALTER TABLE decisions ADD COLUMN s5 REAL;
ALTER TABLE decisions ADD COLUMN s6 REAL;
ALTER TABLE decisions ADD COLUMN s7 REAL;
ALTER TABLE decisions ADD COLUMN s8 REAL;
ALTER TABLE decisions ADD COLUMN s9 REAL;
