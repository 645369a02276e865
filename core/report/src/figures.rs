//! The report's figures, drawn with plotters as SVG text.

use std::collections::{BTreeMap, BTreeSet};

use anyhow::{anyhow, Result};
use plotters::coord::types::RangedCoordf64;
use plotters::coord::Shift;
use plotters::element::DashedPathElement;
use plotters::prelude::*;

use crate::runs::Group;
use crate::stats::{five_numbers, wilson};

/// Where each group sits: its slot (a run, or a variant of a run) along the
/// x axis and its mode within the slot.
struct Layout {
    slots: Vec<String>,
    modes: Vec<String>,
    /// Per group: (slot, mode) indices.
    places: Vec<(usize, usize)>,
}

impl Layout {
    fn of(groups: &[Group<'_>]) -> Layout {
        let (mut slots, mut modes, mut places) = (Vec::<String>::new(), Vec::<String>::new(), Vec::new());
        for (g, slot) in groups.iter().zip(slot_labels(groups)) {
            let index = |names: &mut Vec<String>, name: String| {
                names.iter().position(|n| *n == name).unwrap_or_else(|| {
                    names.push(name);
                    names.len() - 1
                })
            };
            places.push((index(&mut slots, slot), index(&mut modes, g.mode.to_string())));
        }
        Layout { slots, modes, places }
    }

    const BAR: f64 = 0.8;

    /// The centre of group `i`'s bar, and the bar's width.
    fn x(&self, i: usize) -> (f64, f64) {
        let (slot, mode) = self.places[i];
        let width = Self::BAR / self.modes.len() as f64;
        (slot as f64 - Self::BAR / 2.0 + width * (mode as f64 + 0.5), width)
    }

    fn slot_label(&self, x: f64) -> String {
        let slot = x.round();
        if (x - slot).abs() > 1e-6 || slot < 0.0 {
            return String::new();
        }
        self.slots.get(slot as usize).cloned().unwrap_or_default()
    }

    fn x_range(&self) -> Range {
        -0.5..self.slots.len() as f64 - 0.5
    }
}

/// What tells each group's run or variant apart from the others': within one
/// run, only the parts of the variant's name that differ between variants.
pub fn slot_labels(groups: &[Group<'_>]) -> Vec<String> {
    let labels = one_run_variants(groups).map(|variants| distinguishing_labels(&variants));
    groups
        .iter()
        .map(|g| match (&labels, g.variant) {
            (Some(labels), Some(variant)) => labels[variant].clone(),
            _ => g.name(),
        })
        .collect()
}

/// The variants' names when every group is a variant of one run.
fn one_run_variants<'a>(groups: &[Group<'a>]) -> Option<Vec<&'a str>> {
    let one_run = groups.iter().all(|g| std::ptr::eq(g.run, groups[0].run));
    one_run.then(|| groups.iter().map(|g| g.variant).collect::<Option<Vec<_>>>()).flatten()
}

/// A label per variant name: its `key=value` parts that not every variant
/// shares, and the value alone where a single key tells them apart (an
/// ablation's name, a checkpoint's file).
fn distinguishing_labels(names: &[&str]) -> BTreeMap<String, String> {
    let parts: Vec<Vec<(&str, &str)>> = names.iter().map(|n| vlaps_config::variant_parts(n)).collect();
    let differing: Vec<Vec<(&str, &str)>> = parts
        .iter()
        .map(|p| p.iter().filter(|part| !parts.iter().all(|q| q.contains(part))).cloned().collect())
        .collect();
    let one_key = differing.iter().all(|d| d.len() == 1 && d[0].0 == differing[0][0].0);
    names
        .iter()
        .zip(&differing)
        .map(|(name, d)| {
            let label = match d.as_slice() {
                [] => name.to_string(),
                [(_, value)] if one_key => value.to_string(),
                _ => vlaps_config::variant_name(
                    &d.iter().map(|(k, v)| (k.to_string(), v.to_string())).collect::<Vec<_>>(),
                ),
            };
            (name.to_string(), label)
        })
        .collect()
}

/// Whether the groups are one run's ablations: categories, not points along an axis.
fn ablations(groups: &[Group<'_>]) -> bool {
    let Some(variants) = one_run_variants(groups) else { return false };
    let named: BTreeSet<&str> = variants
        .iter()
        .filter_map(|v| vlaps_config::variant_parts(v).into_iter().find(|(k, _)| *k == vlaps_config::ABLATION))
        .map(|(_, name)| name)
        .collect();
    named.len() > 1
}

/// A mode's colour: the baseline grey, VLAPS blue, anything else from a palette.
fn colour(mode: &str, index: usize) -> RGBColor {
    match mode {
        "vla_only" => RGBColor(140, 140, 140),
        "vlaps" => RGBColor(31, 119, 180),
        _ => {
            let (r, g, b) = Palette99::pick(index + 2).rgb();
            RGBColor(r, g, b)
        }
    }
}

fn failed<E: std::fmt::Debug>(e: E) -> anyhow::Error {
    anyhow!("drawing a figure: {e:?}")
}

const FONT: (&str, u32) = ("sans-serif", 14);

/// Runs `draw` on a white `width` x `height` SVG and returns the SVG text.
fn svg(
    width: u32,
    height: u32,
    draw: impl FnOnce(&DrawingArea<SVGBackend<'_>, Shift>) -> Result<()>,
) -> Result<String> {
    let mut text = String::new();
    {
        let root = SVGBackend::with_string(&mut text, (width, height)).into_drawing_area();
        root.fill(&WHITE).map_err(failed)?;
        draw(&root)?;
        root.present().map_err(failed)?;
    }
    Ok(text)
}

type Chart<'a, 'b> = ChartContext<'a, SVGBackend<'b>, Cartesian2d<RangedCoordf64, RangedCoordf64>>;

type Range = std::ops::Range<f64>;

/// A chart on `area` with its caption, margin and label areas, before its mesh is drawn.
fn chart_on<'a, 'b>(
    area: &'a DrawingArea<SVGBackend<'b>, Shift>,
    caption: &str,
    margin: u32,
    y_label_width: u32,
    (x, y): (Range, Range),
) -> Result<Chart<'a, 'b>> {
    ChartBuilder::on(area)
        .caption(caption, FONT)
        .margin(margin)
        .x_label_area_size(40)
        .y_label_area_size(y_label_width)
        .build_cartesian_2d(x, y)
        .map_err(failed)
}

/// A chart with the layout's slots along x, each labelled under it, and `y` up.
fn slot_chart<'a, 'b>(
    area: &'a DrawingArea<SVGBackend<'b>, Shift>,
    layout: &Layout,
    caption: &str,
    y_label_width: u32,
    y: Range,
    y_desc: Option<&str>,
) -> Result<Chart<'a, 'b>> {
    let mut chart = chart_on(area, caption, 12, y_label_width, (layout.x_range(), y))?;
    let label = |x: &f64| layout.slot_label(*x);
    let mut mesh = chart.configure_mesh();
    mesh.disable_x_mesh().x_labels(layout.slots.len().max(2) * 2 + 1).x_label_formatter(&label).label_style(FONT);
    if let Some(desc) = y_desc {
        mesh.y_desc(desc);
    }
    mesh.draw().map_err(failed)?;
    Ok(chart)
}

/// A chart with the layout's slots at the integers along x, for lines through them.
fn line_chart<'a, 'b>(
    area: &'a DrawingArea<SVGBackend<'b>, Shift>,
    layout: &Layout,
    caption: &str,
    y_label_width: u32,
    y: Range,
) -> Result<Chart<'a, 'b>> {
    let x = -0.25..(layout.slots.len() - 1) as f64 + 0.25;
    let mut chart = chart_on(area, caption, 16, y_label_width, (x, y))?;
    chart
        .configure_mesh()
        .x_labels(layout.slots.len())
        .x_label_formatter(&|x| layout.slot_label(*x))
        .label_style(FONT)
        .draw()
        .map_err(failed)?;
    Ok(chart)
}

/// The chart's legend: its series' labels in a white box, where there are
/// modes to tell apart (one would only cover the data).
fn legend<'a, 'b: 'a>(chart: &mut Chart<'a, 'b>, layout: &Layout) -> Result<()> {
    if layout.modes.len() < 2 {
        return Ok(());
    }
    chart.configure_series_labels().border_style(BLACK).background_style(WHITE).label_font(FONT).draw().map_err(failed)
}

fn width_for(layout: &Layout) -> u32 {
    // Room for each slot's label under it.
    let longest = layout.slots.iter().map(|s| s.chars().count()).max().unwrap_or(0) as u32;
    (240 + (110).max(7 * longest + 20) * layout.slots.len() as u32).clamp(480, 1400)
}

/// Success rate per group with its 95% Wilson interval.
pub fn success_rates(groups: &[Group<'_>]) -> Result<String> {
    let layout = Layout::of(groups);
    svg(width_for(&layout), 360, |root| {
        let mut chart =
            slot_chart(root, &layout, "Success rate (95% Wilson intervals)", 50, 0f64..1.0, Some("success rate"))?;
        for (m, mode) in layout.modes.iter().enumerate() {
            let members: Vec<usize> = (0..groups.len()).filter(|&i| layout.places[i].1 == m).collect();
            let fill = colour(mode, m);
            chart
                .draw_series(members.iter().map(|&i| {
                    let (x, w) = layout.x(i);
                    let rate = groups[i].mean("success_rate").unwrap_or(0.0);
                    Rectangle::new([(x - w / 2.0, 0.0), (x + w / 2.0, rate)], fill.filled())
                }))
                .map_err(failed)?
                .label(mode.clone())
                .legend(move |(x, y)| Rectangle::new([(x, y - 5), (x + 10, y + 5)], fill.filled()));
            chart
                .draw_series(members.iter().filter_map(|&i| {
                    let (x, _) = layout.x(i);
                    let (low, high) = wilson(groups[i].count("successes"), groups[i].count("episodes"))?;
                    Some(PathElement::new(vec![(x, low), (x, high)], BLACK.stroke_width(2)))
                }))
                .map_err(failed)?;
        }
        legend(&mut chart, &layout)?;
        Ok(())
    })
}

/// The wall time of every successful episode per group: a box from the
/// quartiles, whiskers to the extremes, and each episode as a dot.
pub fn runtimes(groups: &[Group<'_>]) -> Result<String> {
    let layout = Layout::of(groups);
    let runtimes: Vec<Vec<f64>> = groups.iter().map(Group::success_runtimes).collect();
    let top = runtimes.iter().flatten().cloned().fold(0.0, f64::max).max(1e-3) * 1.08;
    svg(width_for(&layout), 360, |root| {
        let caption = "Runtime per success (s): each success, quartiles, extremes";
        let mut chart =
            slot_chart(root, &layout, caption, 60, 0f64..top, Some("wall time of a successful episode (s)"))?;
        for (i, values) in runtimes.iter().enumerate() {
            let Some([low, q1, median, q3, high]) = five_numbers(values) else { continue };
            let (x, w) = layout.x(i);
            let line = colour(groups[i].mode, layout.places[i].1);
            let half = w * 0.35;
            chart
                .draw_series([Rectangle::new([(x - half, q1), (x + half, q3)], line.mix(0.25).filled())])
                .map_err(failed)?;
            chart
                .draw_series([
                    PathElement::new(vec![(x - half, median), (x + half, median)], line.stroke_width(3)),
                    PathElement::new(vec![(x, low), (x, q1)], line.stroke_width(1)),
                    PathElement::new(vec![(x, q3), (x, high)], line.stroke_width(1)),
                ])
                .map_err(failed)?;
            // Dots spread across the box in a fixed pattern, so that equal times stay apart.
            chart
                .draw_series(values.iter().enumerate().map(|(j, &t)| {
                    let offset = ((j * 37 % 17) as f64 / 16.0 - 0.5) * half * 1.6;
                    Circle::new((x + offset, t), 2, line.filled())
                }))
                .map_err(failed)?;
        }
        Ok(())
    })
}

/// Work per episode: VLA chunks the VLA computed and simulated steps, means per group.
pub fn work(groups: &[Group<'_>]) -> Result<String> {
    let layout = Layout::of(groups);
    let panels: [(&str, Vec<f64>); 2] = [
        (
            "VLA chunks computed per episode",
            groups.iter().map(|g| g.mean("mean_vla_computed").unwrap_or(0.0)).collect(),
        ),
        (
            "simulated steps per episode (search)",
            groups.iter().map(|g| g.episode_means("sim_steps").unwrap_or(0.0)).collect(),
        ),
    ];
    svg(width_for(&layout), 680, |root| {
        for (area, (title, values)) in root.split_evenly((2, 1)).iter().zip(panels.iter()) {
            let top = values.iter().cloned().fold(0.0, f64::max).max(1.0) * 1.1;
            slot_chart(area, &layout, title, 70, 0f64..top, None)?
                .draw_series(values.iter().enumerate().map(|(i, &v)| {
                    let (x, w) = layout.x(i);
                    Rectangle::new(
                        [(x - w / 2.0, 0.0), (x + w / 2.0, v)],
                        colour(groups[i].mode, layout.places[i].1).filled(),
                    )
                }))
                .map_err(failed)?;
        }
        Ok(())
    })
}

/// With several runs or variants (a checkpoint sweep, say): success rate and
/// median runtime per success against them, a line per mode, as the paper's
/// figures draw checkpoints.
pub fn sweep(groups: &[Group<'_>]) -> Result<Option<String>> {
    let layout = Layout::of(groups);
    // Lines through ablations would join categories that have no order.
    if layout.slots.len() < 2 || ablations(groups) {
        return Ok(None);
    }
    let medians: Vec<Option<f64>> = groups.iter().map(|g| five_numbers(&g.success_runtimes()).map(|f| f[2])).collect();
    let top = medians.iter().flatten().cloned().fold(0.0, f64::max).max(1e-3) * 1.1;
    let text = svg(width_for(&layout), 720, |root| {
        let areas = root.split_evenly((2, 1));
        let mut rates =
            line_chart(&areas[0], &layout, "Success rate against run / variant (95% Wilson band)", 50, 0f64..1.0)?;
        let mut times = line_chart(&areas[1], &layout, "Median runtime per success (s)", 60, 0f64..top)?;
        for (m, mode) in layout.modes.iter().enumerate() {
            let line = colour(mode, m);
            let members: Vec<usize> = (0..groups.len()).filter(|&i| layout.places[i].1 == m).collect();
            let at = |i: usize| layout.places[i].0 as f64;
            let bands: Vec<(f64, (f64, f64))> = members
                .iter()
                .filter_map(|&i| Some((at(i), wilson(groups[i].count("successes"), groups[i].count("episodes"))?)))
                .collect();
            let band: Vec<(f64, f64)> = bands
                .iter()
                .map(|(x, (l, _))| (*x, *l))
                .chain(bands.iter().rev().map(|(x, (_, h))| (*x, *h)))
                .collect();
            rates.draw_series([Polygon::new(band, line.mix(0.15).filled())]).map_err(failed)?;
            rates
                .draw_series(LineSeries::new(
                    members.iter().map(|&i| (at(i), groups[i].mean("success_rate").unwrap_or(0.0))),
                    line.stroke_width(2),
                ))
                .map_err(failed)?
                .label(mode.clone())
                .legend(move |(x, y)| PathElement::new(vec![(x, y), (x + 14, y)], line.stroke_width(2)));
            times
                .draw_series(LineSeries::new(
                    members.iter().filter_map(|&i| Some((at(i), medians[i]?))),
                    line.stroke_width(2),
                ))
                .map_err(failed)?;
        }
        legend(&mut rates, &layout)?;
        Ok(())
    })?;
    Ok(Some(text))
}

/// The share of `episodes` (success, simulated actions) that succeeded having
/// simulated at most x actions, as a step at each success: their success
/// under `episode.max_sim_steps = x`, since a budget changes no episode that
/// stays within it and fails any other.
pub fn success_within(episodes: &[(bool, f64)]) -> Vec<(f64, f64)> {
    let mut spent: Vec<f64> = episodes.iter().filter(|e| e.0).map(|e| e.1).collect();
    spent.sort_by(f64::total_cmp);
    let n = episodes.len() as f64;
    spent.iter().enumerate().map(|(i, &s)| (s, (i + 1) as f64 / n)).collect()
}

/// Success against a per-episode budget of simulated actions (log scale),
/// one step curve per group that searched and a dashed level per group that
/// did not (the policy alone simulates nothing); `None` without a search.
/// Groups whose policy finished their spent budgets are left out: whatever
/// they simulated, the policy may have finished the episode.
pub fn effort(groups: &[Group<'_>]) -> Result<Option<String>> {
    let layout = Layout::of(groups);
    // Per group, (success, simulated actions) of its episodes; `None` for one left out.
    let episodes: Vec<Option<Vec<(bool, f64)>>> = groups
        .iter()
        .map(|g| {
            let readable = !g.policy_finished_spent_budgets();
            readable
                .then(|| g.episodes().map(|e| (e["success"] == true, e["sim_steps"].as_f64().unwrap_or(0.0))).collect())
        })
        .collect();
    let most = episodes.iter().flatten().flatten().map(|e| e.1).fold(0.0, f64::max);
    if most <= 0.0 {
        return Ok(None);
    }
    let (low, high) = (EFFORT_FROM.log10(), most.log10().ceil().max(EFFORT_FROM.log10() + 1.0));
    let text = svg(width_for(&layout).max(640), 400, |root| {
        let caption = "Success under a budget of simulated actions per episode";
        let mut chart = chart_on(root, caption, 16, 50, (low..high, 0f64..1.0))?;
        let ticks = (high - low) as usize + 1;
        chart
            .configure_mesh()
            .x_labels(ticks)
            .x_label_formatter(&|x| actions(10f64.powf(*x)))
            .x_desc("episode.max_sim_steps (log scale)")
            .y_desc("success rate")
            .label_style(FONT)
            .draw()
            .map_err(failed)?;
        for (i, (group, episodes)) in groups.iter().zip(&episodes).enumerate() {
            let Some(episodes) = episodes else { continue };
            let (slot, mode) = layout.places[i];
            let line = match layout.slots.len() {
                1 => colour(group.mode, mode),
                _ => {
                    let (r, g, b) = Palette99::pick(slot).rgb();
                    RGBColor(r, g, b)
                }
            };
            let n = episodes.len().max(1) as f64;
            let label = match layout.slots.len() {
                1 => group.mode.to_string(),
                _ => format!("{} {}", layout.slots[slot], group.mode),
            };
            if episodes.iter().all(|e| e.1 <= 0.0) {
                let level = episodes.iter().filter(|e| e.0).count() as f64 / n;
                chart
                    .draw_series(DashedLineSeries::new([(low, level), (high, level)], 6, 4, line.stroke_width(2)))
                    .map_err(failed)?
                    .label(label)
                    .legend(move |(x, y)| {
                        DashedPathElement::new(vec![(x, y), (x + 14, y)], 4, 2, line.stroke_width(2))
                    });
            } else {
                let start = episodes.iter().filter(|e| e.0 && e.1 <= EFFORT_FROM).count() as f64 / n;
                let mut path = vec![(low, start)];
                for (spent, rate) in success_within(episodes).into_iter().filter(|p| p.0 > EFFORT_FROM) {
                    let previous = path.last().expect("the path starts at the axis").1;
                    path.extend([(spent.log10(), previous), (spent.log10(), rate)]);
                }
                let end = path.last().expect("the path starts at the axis").1;
                path.push((high, end));
                chart
                    .draw_series(LineSeries::new(path, line.stroke_width(2)))
                    .map_err(failed)?
                    .label(label)
                    .legend(move |(x, y)| PathElement::new(vec![(x, y), (x + 14, y)], line.stroke_width(2)));
            }
        }
        chart
            .configure_series_labels()
            .position(SeriesLabelPosition::LowerRight)
            .border_style(BLACK)
            .background_style(WHITE)
            .label_font(FONT)
            .draw()
            .map_err(failed)
    })?;
    Ok(Some(text))
}

/// Where the effort axis starts: a thousand simulated actions.
const EFFORT_FROM: f64 = 1e3;

/// 1000 as "1k", 1000000 as "1M".
fn actions(x: f64) -> String {
    match x {
        x if x >= 1e6 => format!("{:.0}M", x / 1e6),
        x if x >= 1e3 => format!("{:.0}k", x / 1e3),
        x => format!("{x:.0}"),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn success_within_a_budget_steps_up_at_each_success() {
        let episodes = [(true, 20_000.0), (false, 400_000.0), (true, 5_000.0), (true, 200_000.0)];
        assert_eq!(success_within(&episodes), vec![(5_000.0, 0.25), (20_000.0, 0.5), (200_000.0, 0.75)]);
        assert_eq!(actions(30_000.0), "30k");
        assert_eq!(actions(1e6), "1M");
    }
}
