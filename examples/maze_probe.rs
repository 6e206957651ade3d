//! How well networks of a few shapes learn the maze teacher's decisions as plain supervised
//! classification, scored on held-out maps: the measurements behind the maze's encoders
//! (`src/learn/grid.rs`, README "Maze"). Built on candle's own layers, not hilt's models, so
//! that a shape is a few lines to try.
//!
//! ```sh
//! cargo build --release --example maze_probe
//! RAYON_NUM_THREADS=1 target/release/examples/maze_probe MODE [MAPS [EPOCHS [LR]]]
//! ```
//!
//! `MAPS` training maps (seed 0; default 300) and 200 held-out validation maps (seed 2); Adam, batch 32.
//! Modes, the root's decisions (which room next, 5 classes) from the whole image:
//! `root` (the authors' stack), `root-mlp` (one dense layer of 256 on the raw image),
//! `root-crop` (the authors' stack on a 33×33 window centred on the agent), `root-rooms` and
//! `root-rooms8` (a patch grid, 4 or 8 rounds; `CH=16` for 16 channels). The options'
//! actions (4 classes) given the teacher's option: `low` (the authors' stack on the image),
//! `low-crop`, `low-crop64` (the authors' stack, 32 or 64/128 channels, on an 11×11 window),
//! `low-mlp7`, `low-mlp9` (one dense layer on a 7×7 or 9×9 window). `bound`: the best any
//! function of the window and option can do on the training samples.
use std::sync::Arc;
use std::time::Instant;

use candle_core::{DType, Device, Module, Tensor, D};
use candle_nn::{conv2d, linear, Conv2d, Conv2dConfig, Linear, Optimizer, VarBuilder, VarMap};
use hilt::envs::maze::{self, Env, Map, Plan};

struct Sample {
    obs: Vec<f32>,
    pos: (usize, usize),
    option: usize,
    action: usize,
    root: bool,
}

fn walk(seed: u64, i: u64, out: &mut Vec<Sample>) {
    let map = Arc::new(Map::draw(seed, i));
    let plan = Plan::new(&map);
    let mut env = Env::new(map.clone());
    let mut option = env.expert_option(&plan);
    let mut from = env.pos;
    let mut first = true;
    while !env.at_goal() && env.steps() < maze::HORIZON {
        let mut root = first;
        if maze::option_done(option, from, env.pos) {
            option = env.expert_option(&plan);
            from = env.pos;
            root = true;
        }
        first = false;
        let a = env.expert_action(&plan);
        out.push(Sample {
            obs: env.observation(),
            pos: env.pos,
            option,
            action: a,
            root,
        });
        env.act(a);
    }
}

fn data(seed: u64, n: u64) -> Vec<Sample> {
    let mut v = Vec::new();
    for i in 0..n {
        walk(seed, i, &mut v);
    }
    v
}

/// A crop of `size` centred on the agent, channel-first, zeros outside.
fn crop(s: &Sample, size: usize) -> Vec<f32> {
    let r = (size / 2) as i64;
    let mut o = vec![0f32; 3 * size * size];
    for c in 0..3 {
        for dx in 0..size {
            for dy in 0..size {
                let x = s.pos.0 as i64 + dx as i64 - r;
                let y = s.pos.1 as i64 + dy as i64 - r;
                if (0..17).contains(&x) && (0..17).contains(&y) {
                    o[c * size * size + dx * size + dy] =
                        s.obs[c * 289 + x as usize * 17 + y as usize];
                }
            }
        }
    }
    o
}

/// One-hot of the 4×4 windows (stride 4, size 5) holding the agent, normalised.
fn room_mask(s: &Sample) -> Vec<f32> {
    let mut m = vec![0f32; 16];
    let w = |v: usize| -> Vec<usize> {
        let mut r = vec![];
        for k in 0..4 {
            if v >= 4 * k && v <= 4 * k + 4 {
                r.push(k);
            }
        }
        r
    };
    let (xs, ys) = (w(s.pos.0), w(s.pos.1));
    let n = (xs.len() * ys.len()) as f32;
    for &a in &xs {
        for &b in &ys {
            m[a * 4 + b] = 1.0 / n;
        }
    }
    m
}

trait Net {
    /// inputs → logits
    fn forward(&self, x: &Tensor, extra: &Tensor) -> candle_core::Result<Tensor>;
}

/// The authors' stack on the whole image (or a crop), `extra` appended to the dense input.
struct Authors {
    c: Vec<Conv2d>,
    dense: Linear,
    out: Linear,
}
impl Authors {
    fn new(side: usize, extra: usize, classes: usize, ch: [usize; 2], vb: VarBuilder) -> Self {
        let same = Conv2dConfig {
            padding: 1,
            ..Default::default()
        };
        let valid = Conv2dConfig::default();
        let c = vec![
            conv2d(3, ch[0], 3, same, vb.pp("c0")).unwrap(),
            conv2d(ch[0], ch[0], 3, valid, vb.pp("c1")).unwrap(),
            conv2d(ch[0], ch[1], 3, same, vb.pp("c2")).unwrap(),
            conv2d(ch[1], ch[1], 3, valid, vb.pp("c3")).unwrap(),
        ];
        let s1 = (side - 2) / 2;
        let s2 = (s1.max(3) - 2) / 2;
        let flat = ch[1] * s2.max(1) * s2.max(1);
        Authors {
            c,
            dense: linear(flat + extra, 256, vb.pp("d")).unwrap(),
            out: linear(256, classes, vb.pp("o")).unwrap(),
        }
    }
}
impl Net for Authors {
    fn forward(&self, x: &Tensor, extra: &Tensor) -> candle_core::Result<Tensor> {
        let x = self.c[0].forward(x)?.relu()?;
        let x = self.c[1].forward(&x)?.relu()?.max_pool2d(2)?;
        let x = self.c[2].forward(&x)?.relu()?;
        let x = self.c[3].forward(&x)?.relu()?.max_pool2d(2)?;
        let x = x.flatten_from(1)?;
        let x = Tensor::cat(&[&x, extra], 1)?;
        self.out.forward(&self.dense.forward(&x)?.relu()?)
    }
}

/// Room-level: a 5×5 stride-4 conv maps each room (with its walls) to one cell of a 4×4
/// grid, `k` 3×3 convs propagate over the room grid, then read out at the agent's room
/// (`extra` = room mask, 16 values, then anything else) and at global max.
struct Rooms {
    enc: Conv2d,
    enc2: Conv2d,
    prop: Vec<Conv2d>,
    out1: Linear,
    out: Linear,
    ch: usize,
}
impl Rooms {
    fn new(k: usize, ch: usize, extra: usize, classes: usize, vb: VarBuilder) -> Self {
        let s4 = Conv2dConfig {
            stride: 4,
            ..Default::default()
        };
        let same = Conv2dConfig {
            padding: 1,
            ..Default::default()
        };
        Rooms {
            enc: conv2d(3, ch, 5, s4, vb.pp("e")).unwrap(),
            enc2: conv2d(ch, ch, 1, Default::default(), vb.pp("e2")).unwrap(),
            prop: (0..k)
                .map(|i| conv2d(2 * ch, ch, 3, same, vb.pp(format!("p{i}"))).unwrap())
                .collect(),
            out1: linear(2 * ch + extra - 16, 128, vb.pp("o1")).unwrap(),
            out: linear(128, classes, vb.pp("o")).unwrap(),
            ch,
        }
    }
}
impl Net for Rooms {
    fn forward(&self, x: &Tensor, extra: &Tensor) -> candle_core::Result<Tensor> {
        let e = self.enc2.forward(&self.enc.forward(x)?.relu()?)?.relu()?; // b×ch×4×4
        let mut h = e.zeros_like()?;
        for p in &self.prop {
            h = p.forward(&Tensor::cat(&[&e, &h], 1)?)?.relu()?;
        }
        let b = x.dim(0)?;
        let mask = extra.narrow(1, 0, 16)?.reshape((b, 1, 16))?;
        let hf = h.reshape((b, self.ch, 16))?;
        let at = hf.broadcast_mul(&mask)?.sum(D::Minus1)?; // b×ch
        let glob = hf.max(D::Minus1)?;
        let rest = extra.narrow(1, 16, extra.dim(1)? - 16)?;
        let z = Tensor::cat(&[&at, &glob, &rest], 1)?;
        self.out.forward(&self.out1.forward(&z)?.relu()?)
    }
}

struct Mlp {
    d: Linear,
    o: Linear,
}
impl Net for Mlp {
    fn forward(&self, x: &Tensor, extra: &Tensor) -> candle_core::Result<Tensor> {
        let z = Tensor::cat(&[&x.flatten_from(1)?, extra], 1)?;
        self.o.forward(&self.d.forward(&z)?.relu()?)
    }
}

struct Set {
    x: Tensor,
    extra: Tensor,
    y: Tensor,
}

fn train(
    name: &str,
    net: &dyn Net,
    vm: &VarMap,
    tr: &Set,
    te: &Set,
    epochs: usize,
    lr: f64,
) -> candle_core::Result<()> {
    let mut opt = candle_nn::AdamW::new(
        vm.all_vars(),
        candle_nn::ParamsAdamW {
            lr,
            weight_decay: 0.0,
            ..Default::default()
        },
    )?;
    let n = tr.x.dim(0)?;
    let bs = 32;
    let t0 = Instant::now();
    let mut rng = 12345u64;
    for ep in 0..epochs {
        let mut idx: Vec<u32> = (0..n as u32).collect();
        for i in (1..n).rev() {
            rng ^= rng << 13;
            rng ^= rng >> 7;
            rng ^= rng << 17;
            idx.swap(i, (rng % (i as u64 + 1)) as usize);
        }
        for chunk in idx.chunks(bs) {
            let ix = Tensor::new(chunk, &Device::Cpu)?;
            let x = tr.x.index_select(&ix, 0)?;
            let e = tr.extra.index_select(&ix, 0)?;
            let y = tr.y.index_select(&ix, 0)?;
            let loss = candle_nn::loss::cross_entropy(&net.forward(&x, &e)?, &y)?;
            opt.backward_step(&loss)?;
        }
        let acc = |s: &Set| -> candle_core::Result<f32> {
            let p = net.forward(&s.x, &s.extra)?.argmax(D::Minus1)?;
            p.eq(&s.y)?
                .to_dtype(DType::F32)?
                .mean_all()?
                .to_scalar::<f32>()
        };
        println!(
            "{name} epoch {} train {:.3} test {:.3} ({:.0} s)",
            ep + 1,
            acc(tr)?,
            acc(te)?,
            t0.elapsed().as_secs_f64()
        );
    }
    Ok(())
}

fn set(
    samples: &[&Sample],
    img: impl Fn(&Sample) -> Vec<f32>,
    side: usize,
    extra: impl Fn(&Sample) -> Vec<f32>,
    label: impl Fn(&Sample) -> u32,
) -> Set {
    let n = samples.len();
    let x: Vec<f32> = samples.iter().flat_map(|s| img(s)).collect();
    let e: Vec<Vec<f32>> = samples.iter().map(|s| extra(s)).collect();
    let ed = e[0].len();
    let y: Vec<u32> = samples.iter().map(|s| label(s)).collect();
    Set {
        x: Tensor::from_vec(x, (n, 3, side, side), &Device::Cpu).unwrap(),
        extra: Tensor::from_vec(e.concat(), (n, ed), &Device::Cpu).unwrap(),
        y: Tensor::from_vec(y, n, &Device::Cpu).unwrap(),
    }
}

fn main() -> candle_core::Result<()> {
    let args: Vec<String> = std::env::args().collect();
    let what = args.get(1).map(String::as_str).unwrap_or("root");
    let maps: u64 = args.get(2).and_then(|s| s.parse().ok()).unwrap_or(300);
    let epochs: usize = args.get(3).and_then(|s| s.parse().ok()).unwrap_or(10);
    let lr: f64 = args.get(4).and_then(|s| s.parse().ok()).unwrap_or(1e-3);
    let train_s = data(0, maps);
    // The validation maps (seed 2), not the benchmark's test maps (seed 1).
    let test_s = data(2, 200);
    let onehot = |o: usize| {
        let mut v = vec![0f32; 5];
        v[o] = 1.0;
        v
    };
    let vm = VarMap::new();
    let vb = VarBuilder::from_varmap(&vm, DType::F32, &Device::Cpu);
    let pick = |v: &'static [Sample], root: bool| -> Vec<&'static Sample> {
        v.iter().filter(|s| !root || s.root).collect()
    };
    let train_s: &'static [Sample] = Box::leak(train_s.into_boxed_slice());
    let test_s: &'static [Sample] = Box::leak(test_s.into_boxed_slice());
    match what {
        "root-crop" => {
            let (tr, te) = (pick(train_s, true), pick(test_s, true));
            let z = |_: &Sample| Vec::<f32>::new();
            let mk = |v: &[&Sample]| {
                let mut s = set(v, |s| crop(s, 33), 33, |_| vec![0.0], |s| s.option as u32);
                s.extra =
                    Tensor::zeros((s.x.dim(0).unwrap(), 0), DType::F32, &Device::Cpu).unwrap();
                let _ = z;
                s
            };
            let net = Authors::new(33, 0, 5, [32, 64], vb);
            train("root crop33", &net, &vm, &mk(&tr), &mk(&te), epochs, lr)?;
        }
        "root" | "root-rooms" | "root-rooms8" => {
            let (tr, te) = (pick(train_s, true), pick(test_s, true));
            println!("root decisions: {} train, {} test", tr.len(), te.len());
            let full = |s: &Sample| s.obs.clone();
            let mk = |v: &[&Sample]| set(v, full, 17, room_mask, |s| s.option as u32);
            let (a, b) = (mk(&tr), mk(&te));
            if what == "root" {
                let net = Authors::new(17, 0, 5, [32, 64], vb);
                let a = Set {
                    extra: Tensor::zeros((a.x.dim(0)?, 0), DType::F32, &Device::Cpu)?,
                    ..a
                };
                let b = Set {
                    extra: Tensor::zeros((b.x.dim(0)?, 0), DType::F32, &Device::Cpu)?,
                    ..b
                };
                train("root authors", &net, &vm, &a, &b, epochs, lr)?;
            } else {
                let k = if what == "root-rooms8" { 8 } else { 4 };
                let ch: usize = std::env::var("CH")
                    .ok()
                    .and_then(|v| v.parse().ok())
                    .unwrap_or(32);
                let net = Rooms::new(k, ch, 16, 5, vb);
                train(what, &net, &vm, &a, &b, epochs, lr)?;
            }
        }
        "low" | "low-crop" | "low-crop64" => {
            let (tr, te) = (pick(train_s, false), pick(test_s, false));
            println!("low steps: {} train, {} test", tr.len(), te.len());
            if what == "low" {
                let mk = |v: &[&Sample]| {
                    set(
                        v,
                        |s| s.obs.clone(),
                        17,
                        |s| onehot(s.option),
                        |s| s.action as u32,
                    )
                };
                let net = Authors::new(17, 5, 4, [32, 64], vb);
                train("low authors", &net, &vm, &mk(&tr), &mk(&te), epochs, lr)?;
            } else {
                let mk = |v: &[&Sample]| {
                    set(
                        v,
                        |s| crop(s, 11),
                        11,
                        |s| onehot(s.option),
                        |s| s.action as u32,
                    )
                };
                let ch = if what == "low-crop64" {
                    [64, 128]
                } else {
                    [32, 32]
                };
                let net = Authors::new(11, 5, 4, ch, vb);
                train("low crop11", &net, &vm, &mk(&tr), &mk(&te), epochs, lr)?;
            }
        }
        "low-mlp7" | "low-mlp9" => {
            let size = if what == "low-mlp7" { 7 } else { 9 };
            let (tr, te) = (pick(train_s, false), pick(test_s, false));
            let mk = |v: &[&Sample]| {
                set(
                    v,
                    |s| crop(s, size),
                    size,
                    |s| onehot(s.option),
                    |s| s.action as u32,
                )
            };
            let net = Mlp {
                d: linear(3 * size * size + 5, 256, vb.pp("d")).unwrap(),
                o: linear(256, 4, vb.pp("o")).unwrap(),
            };
            train(what, &net, &vm, &mk(&tr), &mk(&te), epochs, lr)?;
        }
        "root-mlp" => {
            let (tr, te) = (pick(train_s, true), pick(test_s, true));
            let mk =
                |v: &[&Sample]| set(v, |s| s.obs.clone(), 17, |_| vec![0.0], |s| s.option as u32);
            let net = Mlp {
                d: linear(867 + 1, 256, vb.pp("d")).unwrap(),
                o: linear(256, 5, vb.pp("o")).unwrap(),
            };
            train(what, &net, &vm, &mk(&tr), &mk(&te), epochs, lr)?;
        }
        "bound" => {
            // The best any function of (crop, option) can do on the training samples.
            for size in [5usize, 7, 11, 17, 33] {
                let mut m: std::collections::HashMap<(Vec<i32>, usize), [usize; 4]> =
                    Default::default();
                for s in train_s {
                    let k: Vec<i32> = crop(s, size).iter().map(|v| (v * 10.0) as i32).collect();
                    m.entry((k, s.option)).or_default()[s.action] += 1;
                }
                let best: usize = m.values().map(|c| *c.iter().max().unwrap()).sum();
                println!(
                    "crop {size}: {} keys, majority bound {:.4}",
                    m.len(),
                    best as f64 / train_s.len() as f64
                );
            }
        }
        _ => panic!("root | root-rooms | root-rooms8 | low | low-crop"),
    }
    Ok(())
}
