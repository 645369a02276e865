//! Task predicates with LIBERO's semantics (LIBERO's `envs/predicates/` and
//! `envs/object_states/base_object_states.py`), on MuJoCo ids.

use mujoco_rs::prelude::*;

use crate::config::PredicateConfig;
use crate::control::find;

type Data = MjData<std::sync::Arc<MjModel>>;

/// The geoms of a body and all bodies below it: what "contact with an object" means.
#[derive(Debug, Clone)]
struct Subtree {
    body: usize,
    geoms: Vec<bool>,
}

/// Whether `body` is `top` or hangs below it.
pub fn is_below(model: &MjModel, mut body: usize, top: usize) -> bool {
    let parents = model.body_parentid();
    loop {
        if body == top {
            return true;
        }
        if body == 0 {
            return false;
        }
        body = parents[body] as usize;
    }
}

impl Subtree {
    fn new(model: &MjModel, body: usize) -> Self {
        let geoms = model.geom_bodyid().iter().map(|&b| is_below(model, b as usize, body)).collect();
        Subtree { body, geoms }
    }
}

#[derive(Debug, Clone)]
enum Threshold {
    Above(f64),
    AtLeast(f64),
    Below(f64),
}

impl Threshold {
    fn holds(&self, q: f64) -> bool {
        match *self {
            Threshold::Above(t) => q > t,
            Threshold::AtLeast(t) => q >= t,
            Threshold::Below(t) => q < t,
        }
    }
}

#[derive(Debug, Clone)]
enum Predicate {
    OnObject { object: Subtree, target: Subtree },
    OnRegion { object: Subtree, site: Region, support: Option<Subtree> },
    In { object: Subtree, site: Region },
    AnyJoint { joints: Vec<Joint>, threshold: Threshold },
    AllJoints { joints: Vec<Joint>, threshold: Threshold },
    Up { object: usize, height: f64 },
}

/// A joint of an articulated fixture and its qpos address.
#[derive(Debug, Clone, Copy)]
pub struct Joint {
    pub id: usize,
    pub qpos: usize,
}

/// A region site and its half-extents (LIBERO keeps its own copy of the size).
#[derive(Debug, Clone)]
struct Region {
    site: usize,
    size: [f64; 3],
}

/// Where a goal puts its object: on a body, or in (or on) a region site.
#[derive(Debug, Clone, Copy)]
pub enum PlacementTarget {
    Body(usize),
    Region { site: usize, size: [f64; 3], inside: bool },
}

/// What a predicate asks for, as the goal observation names it.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Kind {
    On,
    In,
    Open,
    Close,
    TurnOn,
    TurnOff,
    Up,
}

/// What a predicate moves: an object to a place, or joints past a value.
#[derive(Debug, Clone)]
pub enum Role {
    Place {
        object: usize,
        target: PlacementTarget,
    },
    Move {
        joints: Vec<Joint>,
        goal: f64,
        rising: bool,
    },
    /// Not observed (`up`: no suite's goal observation needs it).
    Lift,
}

/// A conjunction of predicates: a task's goal (success: all hold), or the
/// conditions its placements need first (a drawer open before putting into it).
#[derive(Debug, Clone)]
pub struct Goal(Vec<(Kind, Predicate)>);

fn threshold(above: Option<f64>, below: Option<f64>, what: &str) -> Result<Threshold, String> {
    match (above, below) {
        (Some(a), None) => Ok(Threshold::Above(a)),
        (None, Some(b)) => Ok(Threshold::Below(b)),
        _ => Err(format!("{what} needs exactly one of `above` and `below`")),
    }
}

impl Goal {
    /// A task's goal: at least one predicate.
    pub fn compile(model: &MjModel, specs: &[PredicateConfig]) -> Result<Self, String> {
        if specs.is_empty() {
            return Err("a task's goal needs at least one predicate".into());
        }
        Self::compile_conditions(model, specs)
    }

    /// Any number of predicates (none: nothing to hold first).
    pub fn compile_conditions(model: &MjModel, specs: &[PredicateConfig]) -> Result<Self, String> {
        let body = |name: &str| find(model, MjtObjBase::mjOBJ_BODY, name, "body");
        let subtree = |name: &str| body(name).map(|b| Subtree::new(model, b));
        let joints = |names: &[String]| {
            names
                .iter()
                .map(|j| {
                    find(model, MjtObjBase::mjOBJ_JOINT, j, "joint")
                        .map(|id| Joint { id, qpos: model.jnt_qposadr()[id] as usize })
                })
                .collect::<Result<Vec<_>, _>>()
        };
        let region = |name: &str, size: &Option<[f64; 3]>| {
            find(model, MjtObjBase::mjOBJ_SITE, name, "site")
                .map(|site| Region { site, size: size.unwrap_or(model.site_size()[site]) })
        };
        let predicates = specs
            .iter()
            .map(|spec| {
                Ok(match spec {
                    PredicateConfig::On { object, target, size, support } => {
                        let object = subtree(object)?;
                        let on = match model.name_to_id(MjtObjBase::mjOBJ_BODY, target) {
                            Some(b) if size.is_none() && support.is_none() => {
                                Predicate::OnObject { object, target: Subtree::new(model, b) }
                            }
                            Some(_) => {
                                return Err(format!(
                                    "On: '{target}' is a body; `size` and `support` apply to region sites only"
                                ))
                            }
                            None if model.name_to_id(MjtObjBase::mjOBJ_SITE, target).is_none() => {
                                return Err(format!("On: the scene has no body or site named '{target}'"))
                            }
                            None => Predicate::OnRegion {
                                object,
                                site: region(target, size)?,
                                support: support.as_deref().map(subtree).transpose()?,
                            },
                        };
                        (Kind::On, on)
                    }
                    PredicateConfig::In { object, region: site, size } => {
                        (Kind::In, Predicate::In { object: subtree(object)?, site: region(site, size)? })
                    }
                    PredicateConfig::Open { joints: j, above, below } => (
                        Kind::Open,
                        Predicate::AnyJoint { joints: joints(j)?, threshold: threshold(*above, *below, "open")? },
                    ),
                    PredicateConfig::Close { joints: j, above, below } => (
                        Kind::Close,
                        Predicate::AllJoints { joints: joints(j)?, threshold: threshold(*above, *below, "close")? },
                    ),
                    PredicateConfig::TurnOn { joints: j, threshold } => (
                        Kind::TurnOn,
                        Predicate::AnyJoint { joints: joints(j)?, threshold: Threshold::AtLeast(*threshold) },
                    ),
                    PredicateConfig::TurnOff { joints: j, threshold } => (
                        Kind::TurnOff,
                        Predicate::AllJoints { joints: joints(j)?, threshold: Threshold::Below(*threshold) },
                    ),
                    PredicateConfig::Up { object, height } => {
                        (Kind::Up, Predicate::Up { object: body(object)?, height: *height })
                    }
                })
            })
            .collect::<Result<Vec<_>, String>>()?;
        Ok(Goal(predicates))
    }

    /// Each predicate's kind and what it moves, in the goal's order.
    pub fn parts(&self) -> impl Iterator<Item = (Kind, Role)> + '_ {
        self.0.iter().map(|(kind, p)| {
            let role = match p {
                Predicate::OnObject { object, target } => {
                    Role::Place { object: object.body, target: PlacementTarget::Body(target.body) }
                }
                Predicate::OnRegion { object, site, .. } => Role::Place {
                    object: object.body,
                    target: PlacementTarget::Region { site: site.site, size: site.size, inside: false },
                },
                Predicate::In { object, site } => Role::Place {
                    object: object.body,
                    target: PlacementTarget::Region { site: site.site, size: site.size, inside: true },
                },
                Predicate::AnyJoint { joints, threshold } | Predicate::AllJoints { joints, threshold } => {
                    let (goal, rising) = match *threshold {
                        Threshold::Above(t) | Threshold::AtLeast(t) => (t, true),
                        Threshold::Below(t) => (t, false),
                    };
                    Role::Move { joints: joints.clone(), goal, rising }
                }
                Predicate::Up { .. } => Role::Lift,
            };
            (*kind, role)
        })
    }

    /// Whether every predicate holds in `data` (positions and contacts as last computed).
    pub fn holds(&self, data: &Data) -> bool {
        self.0.iter().all(|(_, p)| p.holds(data))
    }

    /// Whether each predicate holds, in the goal's order.
    pub fn each_holds(&self, data: &Data) -> Vec<bool> {
        self.0.iter().map(|(_, p)| p.holds(data)).collect()
    }
}

fn in_contact(data: &Data, a: &Subtree, b: &Subtree) -> bool {
    data.contact().iter().any(|c| {
        let (g1, g2) = (c.geom[0] as usize, c.geom[1] as usize);
        (a.geoms[g1] && b.geoms[g2]) || (a.geoms[g2] && b.geoms[g1])
    })
}

/// `R p` with R row-major: LIBERO rotates the offset by the site's xmat as stored.
fn rotate(r: &[f64; 9], p: [f64; 3]) -> [f64; 3] {
    [
        r[0] * p[0] + r[1] * p[1] + r[2] * p[2],
        r[3] * p[0] + r[4] * p[1] + r[5] * p[2],
        r[6] * p[0] + r[7] * p[1] + r[8] * p[2],
    ]
}

impl Predicate {
    fn holds(&self, data: &Data) -> bool {
        match self {
            Predicate::OnObject { object, target } => {
                let (a, b) = (data.xpos()[object.body], data.xpos()[target.body]);
                b[2] <= a[2]
                    && in_contact(data, target, object)
                    && ((a[0] - b[0]).powi(2) + (a[1] - b[1]).powi(2)).sqrt() < 0.03
            }
            Predicate::OnRegion { object, site: Region { site, size }, support } => {
                let p = data.xpos()[object.body];
                let s = data.site_xpos()[*site];
                let d = rotate(&data.site_xmat()[*site], [p[0] - s[0], p[1] - s[1], p[2] - s[2]]);
                let within =
                    size[2] - 0.005 < d[2] && d[2] < size[2] + 0.10 && d[0].abs() < size[0] && d[1].abs() < size[1];
                within && support.as_ref().is_none_or(|f| in_contact(data, f, object))
            }
            Predicate::In { object, site: Region { site, size } } => {
                let p = data.xpos()[object.body];
                let s = data.site_xpos()[*site];
                let extent = rotate(&data.site_xmat()[*site], *size).map(f64::abs);
                (0..3).all(|k| {
                    let low = s[k] - extent[k] - if k == 2 { 0.01 } else { 0.0 };
                    low < p[k] && p[k] < s[k] + extent[k]
                })
            }
            Predicate::AnyJoint { joints, threshold } => joints.iter().any(|j| threshold.holds(data.qpos()[j.qpos])),
            Predicate::AllJoints { joints, threshold } => joints.iter().all(|j| threshold.holds(data.qpos()[j.qpos])),
            Predicate::Up { object, height } => data.xpos()[*object][2] >= *height,
        }
    }
}
