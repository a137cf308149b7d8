//! Episodes (expert demonstrations or DataEnv rollouts) as flat step tensors on the device, and batches of
//! whole episodes that also know each step's place in a padded `[episodes, horizon]` grid (for the history
//! encoder).
use tch::{Device, Kind, Tensor};

use cac_core::features::Schema;

pub struct Episodes {
    /// Normalised features `[steps, 125]`.
    x: Tensor,
    /// Actions `[steps]`.
    a: Tensor,
    condition: Vec<i64>,
    start: Vec<usize>,
    len: Vec<usize>,
    device: Device,
}

/// The steps of some episodes, in episode order.
pub struct Seq {
    pub x: Tensor,
    pub a: Tensor,
    /// Each step's episode condition (expert driver index).
    pub condition: Tensor,
    /// Each step's index into the padded grid: `episode * horizon + t`.
    pub pos: Tensor,
    pub episodes: i64,
    pub horizon: i64,
    /// Each step's index among the source's steps (to gather per-step targets).
    pub idx: Tensor,
}

impl Episodes {
    /// `feats` holds one normalised row of `schema` per step, episode after episode, with `lens` steps each.
    pub fn new(
        schema: Schema,
        feats: &[f32],
        actions: &[i64],
        lens: &[usize],
        condition: Vec<i64>,
        device: Device,
    ) -> Episodes {
        let steps = actions.len();
        assert_eq!(feats.len(), steps * schema.len());
        assert_eq!(lens.iter().sum::<usize>(), steps);
        assert_eq!(condition.len(), lens.len());
        let start = lens
            .iter()
            .scan(0, |acc, &n| {
                let s = *acc;
                *acc += n;
                Some(s)
            })
            .collect();
        Episodes {
            x: Tensor::from_slice(feats)
                .reshape([steps as i64, schema.len() as i64])
                .to_device(device),
            a: Tensor::from_slice(actions).to_device(device),
            condition,
            start,
            len: lens.to_vec(),
            device,
        }
    }

    pub fn len(&self) -> usize {
        self.len.len()
    }

    pub fn is_empty(&self) -> bool {
        self.len.is_empty()
    }

    pub fn steps(&self) -> usize {
        self.len.iter().sum()
    }

    pub fn episode_len(&self, e: usize) -> usize {
        self.len[e]
    }

    pub fn episode_start(&self, e: usize) -> usize {
        self.start[e]
    }

    pub fn all(&self) -> Seq {
        self.batch(&(0..self.len()).collect::<Vec<_>>())
    }

    pub fn batch(&self, ids: &[usize]) -> Seq {
        let horizon = ids.iter().map(|&e| self.len[e]).max().unwrap_or(1).max(1) as i64;
        let (mut idx, mut pos, mut cond) = (Vec::new(), Vec::new(), Vec::new());
        for (b, &e) in ids.iter().enumerate() {
            for t in 0..self.len[e] {
                idx.push((self.start[e] + t) as i64);
                pos.push(b as i64 * horizon + t as i64);
                cond.push(self.condition[e]);
            }
        }
        let on = |v: &[i64]| Tensor::from_slice(v).to_device(self.device);
        let idx = on(&idx);
        Seq {
            x: self.x.index_select(0, &idx),
            a: self.a.index_select(0, &idx),
            condition: on(&cond),
            pos: on(&pos),
            episodes: ids.len() as i64,
            horizon,
            idx,
        }
    }
}

impl Seq {
    /// Per-step values `[steps, d]` laid out on the padded grid `[episodes, horizon, d]` (zeros elsewhere).
    pub fn padded(&self, values: &Tensor) -> Tensor {
        let cells = self.episodes * self.horizon;
        let mut shape = values.size();
        shape[0] = cells;
        let grid = Tensor::zeros(&shape, (values.kind(), values.device()));
        let grid = grid.index_copy(0, &self.pos, values);
        shape[0] = self.horizon;
        shape.insert(0, self.episodes);
        grid.reshape(&shape)
    }

    /// The inverse of [`Seq::padded`]: the steps' values out of a `[episodes, horizon, d]` grid.
    pub fn unpadded(&self, grid: &Tensor) -> Tensor {
        let d = grid.size()[2];
        grid.reshape([-1, d]).index_select(0, &self.pos)
    }
}

/// A float tensor on `device`, for per-step targets.
pub fn floats(v: &[f32], device: Device) -> Tensor {
    Tensor::from_slice(v).to_device(device).to_kind(Kind::Float)
}
