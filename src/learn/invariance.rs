//! Images of demonstrations under the invariance a schema declares ([`OrdinalSpec`]): a
//! training job adds `config.invariant_images` of them per demonstration to what it trains on.
//!
//! An image relabels the values a demonstration shows in its ordinal blocks by a random
//! strictly increasing map: the `k` distinct values it shows go to a random set of `k`
//! values of the alphabet, the smallest to the smallest. Every comparison between them keeps
//! its outcome, so where the teacher's choices depend on those values only through their
//! order (what the declaration promises), the image is a demonstration it would have given,
//! with the same actions and annotation. Few demonstrations compare few of the value pairs
//! (BubbleSort's 20 show 65–92 of its 100 digit pairs); their images compare the rest.
//!
//! Each demonstration's images are drawn from the job's seed and the demonstration's own
//! content (SHA-256 of its observations), not its position: the images of a demo are the
//! same whichever subset of the demos it trains in (a selection's sweep or its refit).

use rand::{seq::index, Rng, SeedableRng};
use sha2::{Digest, Sha256};

use crate::domain::{OrdinalSpec, Schema, Trace};

/// The most images per demonstration a job may ask for.
pub const MAX_PER_DEMO: usize = 64;
/// Images per demonstration by default, when the schema declares an invariance...
pub const DEFAULT_PER_DEMO: usize = 9;
/// ...as long as the demonstrations and their images stay within this many traces: images
/// matter where demonstrations are few, and past that the default adds fewer, then none.
pub const DEFAULT_MAX_TRACES: usize = 2_000;
/// The most traces (demonstrations and images) a job may train on with explicit images.
pub const MAX_TRACES: usize = 100_000;

/// Images per demonstration for `demos` demonstrations: `asked` if given, else the default
/// for `schema` ([`DEFAULT_PER_DEMO`] within [`DEFAULT_MAX_TRACES`] when it declares an
/// invariance, none otherwise).
pub fn per_demo(schema: &Schema, asked: Option<usize>, demos: usize) -> usize {
    match (asked, schema.ordinal()) {
        (Some(k), _) => k,
        (None, None) => 0,
        (None, Some(_)) => (DEFAULT_MAX_TRACES / demos.max(1))
            .saturating_sub(1)
            .min(DEFAULT_PER_DEMO),
    }
}

/// `per_demo` images of each of `demos` under `schema`'s invariance (all of the first
/// demo's, then the next's), drawn from `seed` and each demo's content; none when the schema
/// declares no invariance.
pub fn images(schema: &Schema, demos: &[&Trace], per_demo: usize, seed: u64) -> Vec<Trace> {
    let Some(spec) = schema.ordinal() else {
        return Vec::new();
    };
    let mut out = Vec::with_capacity(demos.len() * per_demo);
    for demo in demos {
        let mut rng = rand::rngs::StdRng::seed_from_u64(seed ^ content_seed(demo));
        for _ in 0..per_demo {
            out.push(relabel(demo, spec, &mut rng));
        }
    }
    out
}

/// The first 8 bytes of the SHA-256 of `trace`'s observations, as a seed.
fn content_seed(trace: &Trace) -> u64 {
    let mut h = Sha256::new();
    for v in trace.observations() {
        h.update(v.to_le_bytes());
    }
    let d = h.finalize();
    u64::from_le_bytes(d[..8].try_into().expect("a SHA-256 has 32 bytes"))
}

/// `trace` with the values its `spec` blocks show relabelled by a random strictly
/// increasing map (see the module doc). A block's value is the index of its largest entry,
/// and the block is moved whole: a block that is not one-hot keeps its shape, shifted.
pub fn relabel(trace: &Trace, spec: &OrdinalSpec, rng: &mut impl Rng) -> Trace {
    let size = spec.size;
    let mut seen = vec![false; size];
    for o in trace.observations().chunks_exact(trace.observation_dim()) {
        for &start in &spec.blocks {
            let block = &o[start..start + size];
            if block.iter().any(|&x| x != 0.0) {
                seen[argmax(block)] = true;
            }
        }
    }
    let from: Vec<usize> = (0..size).filter(|&v| seen[v]).collect();
    let mut to = index::sample(rng, size, from.len()).into_vec();
    to.sort_unstable();
    let mut map: Vec<usize> = (0..size).collect();
    for (&f, &t) in from.iter().zip(&to) {
        map[f] = t;
    }
    let mut moved = vec![0.0; size];
    trace.map_observations(|o| {
        for &start in &spec.blocks {
            let block = &mut o[start..start + size];
            if block.iter().all(|&x| x == 0.0) {
                continue;
            }
            let value = argmax(block);
            let shift = map[value] as isize - value as isize;
            moved.fill(0.0);
            for (v, &x) in block.iter().enumerate() {
                let w = v as isize + shift;
                if (0..size as isize).contains(&w) {
                    moved[w as usize] = x;
                }
            }
            block.copy_from_slice(&moved);
        }
    })
}

fn argmax(block: &[f32]) -> usize {
    let mut best = 0;
    for (i, &x) in block.iter().enumerate() {
        if x > block[best] {
            best = i;
        }
    }
    best
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::domain::{ActionSpec, StepSpec, TraceSpec};

    fn schema(ordinal: bool) -> Schema {
        let s = Schema::new(7, vec![ActionSpec::named("a")], 0).unwrap();
        if ordinal {
            s.with_ordinal(OrdinalSpec {
                size: 3,
                blocks: vec![0, 4],
            })
            .unwrap()
        } else {
            s
        }
    }

    fn trace(schema: &Schema, steps: &[[f32; 7]]) -> Trace {
        let steps = steps
            .iter()
            .enumerate()
            .map(|(t, o)| StepSpec {
                observation: o.to_vec(),
                action: (t + 1 < steps.len()).then(|| "a".to_string()),
                arg: None,
                value: None,
            })
            .collect();
        let spec = TraceSpec {
            task: vec![],
            steps,
            annotation: None,
        };
        Trace::parse(spec, schema).unwrap()
    }

    #[test]
    fn an_image_keeps_the_order_of_the_values_it_relabels_and_every_other_dimension() {
        let s = schema(true);
        // Values 0 and 2 in the two blocks (dimensions 0–2 and 4–6); dimension 3 is in none.
        let t = trace(
            &s,
            &[
                [1.0, 0.0, 0.0, 0.5, 0.0, 0.0, 1.0],
                [0.0, 0.0, 1.0, 0.25, 1.0, 0.0, 0.0],
            ],
        );
        let mut rng = rand::rngs::StdRng::seed_from_u64(1);
        let mut images = std::collections::HashSet::new();
        for _ in 0..50 {
            let i = relabel(&t, s.ordinal().unwrap(), &mut rng);
            let value = |o: &[f32], at: usize| argmax(&o[at..at + 3]);
            let (o0, o1) = (i.observation(0), i.observation(1));
            // The value the demo shows as 0 stays below the one it shows as 2.
            assert!(value(o0, 0) < value(o1, 0), "{o0:?} {o1:?}");
            assert_eq!(value(o0, 0), value(o1, 4));
            assert_eq!(value(o0, 4), value(o1, 0));
            assert_eq!((o0[3], o1[3]), (0.5, 0.25));
            for o in [o0, o1] {
                assert_eq!(o[..3].iter().sum::<f32>(), 1.0);
                assert_eq!(o[4..].iter().sum::<f32>(), 1.0);
            }
            assert_eq!(i.actions(), t.actions());
            images.insert((value(o0, 0), value(o1, 0)));
        }
        // Two values of three in order: (0,1), (0,2) and (1,2), each drawn.
        assert_eq!(images.len(), 3, "{images:?}");
    }

    #[test]
    fn images_follow_a_demo_whatever_else_trains_and_none_come_without_a_declaration() {
        let s = schema(true);
        let a = trace(&s, &[[1.0, 0.0, 0.0, 0.0, 0.0, 1.0, 0.0]; 2]);
        let b = trace(&s, &[[0.0, 1.0, 0.0, 0.0, 0.0, 0.0, 1.0]; 2]);
        let both = images(&s, &[&a, &b], 4, 7);
        assert_eq!(both.len(), 8);
        assert_eq!(images(&s, &[&b], 4, 7), both[4..].to_vec());
        assert_ne!(images(&s, &[&b], 4, 8), both[4..].to_vec());
        assert!(images(&schema(false), &[&a, &b], 4, 7).is_empty());
    }

    #[test]
    fn the_default_adds_nine_images_per_demo_up_to_two_thousand_traces_and_none_undeclared() {
        let (with, without) = (schema(true), schema(false));
        assert_eq!(per_demo(&with, None, 20), 9);
        assert_eq!(per_demo(&with, None, 200), 9);
        assert_eq!(per_demo(&with, None, 400), 4);
        assert_eq!(per_demo(&with, None, 2_000), 0);
        assert_eq!(per_demo(&with, Some(3), 2_000), 3);
        assert_eq!(per_demo(&without, None, 20), 0);
    }
}
