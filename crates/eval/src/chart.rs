//! Success-rate charts drawn by hand with the `image` crate: grouped bars
//! (one group per clutter condition, one bar per series) with Wilson 95 %
//! whiskers, a percent axis, labels and a legend in the built-in font.

use crate::font::{GLYPH_H, draw_text, text_width};
use crate::{EvalReport, Tally};
use image::{Rgb, RgbImage};

const WHITE: Rgb<u8> = Rgb([255, 255, 255]);
const BLACK: Rgb<u8> = Rgb([0, 0, 0]);
const GRID: Rgb<u8> = Rgb([220, 220, 220]);
const AXIS: Rgb<u8> = Rgb([90, 90, 90]);
/// Colour of the pooled (all tasks) series.
const OVERALL: Rgb<u8> = Rgb([60, 60, 60]);
/// Tableau 10.
const PALETTE: [Rgb<u8>; 10] = [
    Rgb([31, 119, 180]),
    Rgb([255, 127, 14]),
    Rgb([44, 160, 44]),
    Rgb([214, 39, 40]),
    Rgb([148, 103, 189]),
    Rgb([140, 86, 75]),
    Rgb([227, 119, 194]),
    Rgb([127, 127, 127]),
    Rgb([188, 189, 34]),
    Rgb([23, 190, 207]),
];

/// One series of a chart: a name and a value per group (`None`: no data).
#[derive(Debug, Clone)]
pub struct ChartSeries {
    /// Legend label.
    pub name: String,
    /// One tally per group.
    pub values: Vec<Option<Tally>>,
    /// Bar colour (`None`: the next palette colour).
    pub colour: Option<Rgb<u8>>,
}

fn fill(img: &mut RgbImage, x0: i64, y0: i64, x1: i64, y1: i64, c: Rgb<u8>) {
    let (w, h) = (i64::from(img.width()), i64::from(img.height()));
    for y in y0.max(0)..y1.min(h) {
        for x in x0.max(0)..x1.min(w) {
            img.put_pixel(x as u32, y as u32, c);
        }
    }
}

/// Draws a grouped bar chart of success rates: `groups` along x, one bar
/// per series in each group, its height the rate, a whisker for the Wilson
/// 95 % interval, the y axis in percent.
pub fn grouped_bar_chart(
    title: &str,
    x_label: &str,
    groups: &[String],
    series: &[ChartSeries],
    width: u32,
    height: u32,
) -> RgbImage {
    let mut img = RgbImage::from_pixel(width.max(1), height.max(1), WHITE);
    let s = (width.min(height) / 250).clamp(1, 3);
    let si = i64::from(s);
    let line_h = i64::from((GLYPH_H + 3) * s);
    let (w, h) = (i64::from(width), i64::from(height));
    let pad = 6 * si;

    // Legend layout: swatch + label items wrapped into rows at the bottom.
    let swatch = i64::from(GLYPH_H * s);
    let mut rows: Vec<Vec<(usize, i64)>> = vec![Vec::new()];
    let mut x = pad;
    for (i, se) in series.iter().enumerate() {
        let item = swatch + 3 * si + i64::from(text_width(&se.name, s)) + 4 * pad;
        if x + item > w - pad && x > pad {
            rows.push(Vec::new());
            x = pad;
        }
        if let Some(r) = rows.last_mut() {
            r.push((i, x));
        }
        x += item;
    }
    let legend_h = rows.len() as i64 * line_h;

    // Plot area.
    let left = pad + i64::from(text_width("100%", s)) + 4 * si;
    let right = w - pad;
    let top = pad + 2 * line_h;
    let bottom = h - pad - legend_h - 2 * line_h - pad;
    draw_text(&mut img, pad, pad, title, s, BLACK);
    if bottom <= top + 4 || right <= left + 4 {
        return img;
    }
    let y_of = |v: f64| bottom - ((bottom - top) as f64 * v.clamp(0.0, 1.0)).round() as i64;
    for pct in (0..=100).step_by(20) {
        let y = y_of(f64::from(pct) / 100.0);
        fill(&mut img, left, y, right, y + 1, GRID);
        let label = format!("{pct}%");
        let tw = i64::from(text_width(&label, s));
        draw_text(
            &mut img,
            left - 4 * si - tw,
            y - swatch / 2,
            &label,
            s,
            AXIS,
        );
    }
    fill(&mut img, left - 1, top, left, bottom + 1, AXIS);
    fill(&mut img, left, bottom, right, bottom + 1, AXIS);

    let ng = groups.len().max(1) as i64;
    let group_w = (right - left) / ng;
    let ns = series.len().max(1) as i64;
    let bar_w = ((group_w * 8 / 10) / ns).max(1);
    let mut next_colour = 0;
    let colours: Vec<Rgb<u8>> = series
        .iter()
        .map(|se| {
            se.colour.unwrap_or_else(|| {
                let c = PALETTE[next_colour % PALETTE.len()];
                next_colour += 1;
                c
            })
        })
        .collect();
    for (g, name) in groups.iter().enumerate() {
        let gx = left + g as i64 * group_w;
        let x0 = gx + (group_w - bar_w * ns) / 2;
        for (k, se) in series.iter().enumerate() {
            let Some(Some(t)) = se.values.get(g) else {
                continue;
            };
            let bx = x0 + k as i64 * bar_w;
            let inner = (bar_w - (bar_w / 6).max(1)).max(1);
            fill(&mut img, bx, y_of(t.rate), bx + inner, bottom, colours[k]);
            // Whisker: the Wilson interval, with caps.
            let cx = bx + inner / 2;
            let (ylo, yhi) = (y_of(t.wilson95.0), y_of(t.wilson95.1));
            fill(
                &mut img,
                cx - (si / 2),
                yhi,
                cx - (si / 2) + si,
                ylo + 1,
                BLACK,
            );
            let cap = (inner / 4).max(si);
            for y in [ylo, yhi] {
                fill(&mut img, cx - cap, y, cx + cap + 1, y + si, BLACK);
            }
            // The rate above the whisker when the bar is wide enough.
            let label = format!("{:.0}", 100.0 * t.rate);
            let tw = i64::from(text_width(&label, 1));
            if tw + 2 <= inner {
                draw_text(
                    &mut img,
                    cx - tw / 2,
                    yhi - i64::from(GLYPH_H) - 3,
                    &label,
                    1,
                    BLACK,
                );
            }
        }
        let tw = i64::from(text_width(name, s));
        draw_text(
            &mut img,
            gx + (group_w - tw) / 2,
            bottom + 4 * si,
            name,
            s,
            BLACK,
        );
    }
    let tw = i64::from(text_width(x_label, s));
    draw_text(
        &mut img,
        left + (right - left - tw) / 2,
        bottom + 4 * si + line_h,
        x_label,
        s,
        AXIS,
    );

    let legend_top = h - pad - legend_h;
    for (r, row) in rows.iter().enumerate() {
        let y = legend_top + r as i64 * line_h;
        for &(i, x) in row {
            fill(&mut img, x, y, x + swatch, y + swatch, colours[i]);
            draw_text(&mut img, x + swatch + 3 * si, y, &series[i].name, s, BLACK);
        }
    }
    img
}

fn group_label(report: &EvalReport, clutter: &str) -> String {
    let counts: Vec<usize> = report
        .trials
        .iter()
        .filter(|t| t.clutter == clutter)
        .map(|t| t.clutter_count)
        .collect();
    if counts.is_empty() {
        return clutter.to_owned();
    }
    let mean = counts.iter().sum::<usize>() as f64 / counts.len() as f64;
    format!("{clutter} (mean {mean:.1})")
}

impl EvalReport {
    /// The success-rate chart: one group per clutter condition (labelled with
    /// the mean number of distractors), one bar per task plus the pooled
    /// rate of all tasks, Wilson 95 % whiskers.
    pub fn chart_png(&self, width: u32, height: u32) -> RgbImage {
        let groups: Vec<String> = self
            .overall
            .iter()
            .map(|(c, _)| group_label(self, c))
            .collect();
        let mut series: Vec<ChartSeries> = Vec::new();
        if self.config.tasks.len() > 1 {
            for task in &self.config.tasks {
                series.push(ChartSeries {
                    name: task.slug(),
                    values: self
                        .overall
                        .iter()
                        .map(|(c, _)| {
                            self.cells
                                .iter()
                                .find(|cell| cell.task == *task && cell.clutter == *c)
                                .map(|cell| Tally::new(cell.successes, cell.trials))
                        })
                        .collect(),
                    colour: None,
                });
            }
        }
        series.push(ChartSeries {
            name: if self.config.tasks.len() > 1 {
                "all tasks".to_owned()
            } else {
                self.config
                    .tasks
                    .first()
                    .map(|t| t.slug())
                    .unwrap_or_default()
            },
            values: self.overall.iter().map(|(_, t)| Some(t.clone())).collect(),
            colour: Some(OVERALL),
        });
        let title = format!(
            "{}: success rate, wilson 95% ({} trials per cell, seed {})",
            self.policy, self.config.trials, self.config.seed
        );
        grouped_bar_chart(&title, "distractors", &groups, &series, width, height)
    }
}

/// The comparison chart: one group per clutter condition (in order of first
/// appearance), one bar per report (policy) with its rate pooled over tasks.
pub fn comparison_chart_png(reports: &[EvalReport], width: u32, height: u32) -> RgbImage {
    let mut groups: Vec<String> = Vec::new();
    for r in reports {
        for (c, _) in &r.overall {
            if !groups.contains(c) {
                groups.push(c.clone());
            }
        }
    }
    let series: Vec<ChartSeries> = reports
        .iter()
        .map(|r| ChartSeries {
            name: r.policy.clone(),
            values: groups
                .iter()
                .map(|g| {
                    r.overall
                        .iter()
                        .find(|(c, _)| c == g)
                        .map(|(_, t)| t.clone())
                })
                .collect(),
            colour: None,
        })
        .collect();
    grouped_bar_chart(
        "success rate by method, all tasks, wilson 95%",
        "distractors",
        &groups,
        &series,
        width,
        height,
    )
}
