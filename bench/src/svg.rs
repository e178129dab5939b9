//! A small SVG line chart (log–log axes), enough for the report's figures without a plotting
//! dependency.

pub struct Series {
    pub name: String,
    pub points: Vec<(f64, f64)>,
}

const COLORS: [&str; 8] = ["#1f77b4", "#d62728", "#2ca02c", "#ff7f0e", "#9467bd", "#8c564b", "#e377c2", "#17becf"];

/// Render series as a log–log line chart.
pub fn loglog(title: &str, x_label: &str, y_label: &str, series: &[Series], x_tick: impl Fn(f64) -> String) -> String {
    let (w, h, ml, mr, mt, mb) = (760.0, 440.0, 70.0, 200.0, 40.0, 50.0);
    let pts = series.iter().flat_map(|s| s.points.iter()).filter(|(x, y)| *x > 0.0 && *y > 0.0);
    let (mut x0, mut x1, mut y0, mut y1) = (f64::MAX, f64::MIN, f64::MAX, f64::MIN);
    for &(x, y) in pts {
        x0 = x0.min(x);
        x1 = x1.max(x);
        y0 = y0.min(y);
        y1 = y1.max(y);
    }
    if x0 > x1 {
        return format!(
            "<svg xmlns='http://www.w3.org/2000/svg' width='{w}' height='60'><text x='10' y='30'>{title}: no data</text></svg>"
        );
    }
    let (lx0, lx1) = (x0.log10(), (x1.log10()).max(x0.log10() + 1e-9));
    let (ly0, ly1) = (y0.log10().floor(), y1.log10().ceil().max(y0.log10().floor() + 1.0));
    let px = |x: f64| ml + (x.log10() - lx0) / (lx1 - lx0) * (w - ml - mr);
    let py = |y: f64| h - mb - (y.log10() - ly0) / (ly1 - ly0) * (h - mt - mb);
    let mut s = format!(
        "<svg xmlns='http://www.w3.org/2000/svg' width='{w}' height='{h}' font-family='sans-serif' font-size='12'>\n<rect width='100%' height='100%' fill='white'/>\n<text x='{}' y='22' font-size='14' text-anchor='middle'>{title}</text>\n",
        (w - mr + ml) / 2.0
    );
    // y grid at decades
    let mut d = ly0;
    while d <= ly1 + 1e-9 {
        let y = h - mb - (d - ly0) / (ly1 - ly0) * (h - mt - mb);
        s += &format!(
            "<line x1='{ml}' x2='{}' y1='{y}' y2='{y}' stroke='#ddd'/><text x='{}' y='{}' text-anchor='end'>{}</text>\n",
            w - mr,
            ml - 6.0,
            y + 4.0,
            fmt_decade(d)
        );
        d += 1.0;
    }
    // x ticks at the data's x values
    let mut xs: Vec<f64> = series.iter().flat_map(|s| s.points.iter().map(|p| p.0)).collect();
    xs.sort_by(f64::total_cmp);
    xs.dedup();
    for x in xs {
        let xp = px(x);
        s += &format!(
            "<line x1='{xp}' x2='{xp}' y1='{mt}' y2='{}' stroke='#eee'/><text x='{xp}' y='{}' text-anchor='middle'>{}</text>\n",
            h - mb,
            h - mb + 16.0,
            x_tick(x)
        );
    }
    s += &format!("<text x='{}' y='{}' text-anchor='middle'>{x_label}</text>\n", (w - mr + ml) / 2.0, h - 8.0);
    s += &format!(
        "<text transform='translate(16,{}) rotate(-90)' text-anchor='middle'>{y_label}</text>\n",
        (h - mb + mt) / 2.0
    );
    for (i, se) in series.iter().enumerate() {
        let c = COLORS[i % COLORS.len()];
        let path: Vec<String> = se
            .points
            .iter()
            .filter(|p| p.0 > 0.0 && p.1 > 0.0)
            .map(|&(x, y)| format!("{:.1},{:.1}", px(x), py(y)))
            .collect();
        s += &format!("<polyline fill='none' stroke='{c}' stroke-width='2' points='{}'/>\n", path.join(" "));
        for p in &path {
            let (a, b) = p.split_once(',').unwrap();
            s += &format!("<circle cx='{a}' cy='{b}' r='3' fill='{c}'/>\n");
        }
        let ly = mt + 16.0 * i as f64 + 10.0;
        s += &format!(
            "<line x1='{}' x2='{}' y1='{ly}' y2='{ly}' stroke='{c}' stroke-width='2'/><text x='{}' y='{}'>{}</text>\n",
            w - mr + 10.0,
            w - mr + 30.0,
            w - mr + 35.0,
            ly + 4.0,
            escape(&se.name)
        );
    }
    s + "</svg>\n"
}

fn fmt_decade(d: f64) -> String {
    let v = 10f64.powf(d);
    if v >= 1.0 { format!("{v:.0}") } else { format!("{v}") }
}

fn escape(s: &str) -> String {
    s.replace('&', "&amp;").replace('<', "&lt;").replace('>', "&gt;")
}

/// Render series as a chart with linear axes (points joined in order), e.g. speed–accuracy.
pub fn linear(title: &str, x_label: &str, y_label: &str, series: &[Series]) -> String {
    let (w, h, ml, mr, mt, mb) = (760.0, 440.0, 70.0, 200.0, 40.0, 50.0);
    let pts: Vec<(f64, f64)> =
        series.iter().flat_map(|s| s.points.iter().copied()).filter(|(x, y)| x.is_finite() && y.is_finite()).collect();
    if pts.is_empty() {
        return format!(
            "<svg xmlns='http://www.w3.org/2000/svg' width='{w}' height='60'><text x='10' y='30'>{title}: no data</text></svg>"
        );
    }
    let (mut x0, mut x1, mut y0, mut y1) = (0.0f64, f64::MIN, 0.0f64, f64::MIN);
    for &(x, y) in &pts {
        x0 = x0.min(x);
        x1 = x1.max(x);
        y0 = y0.min(y);
        y1 = y1.max(y);
    }
    let (x1, y1) = ((x1 * 1.1).max(x0 + 1e-9), (y1 * 1.1).max(y0 + 1e-9));
    let px = |x: f64| ml + (x - x0) / (x1 - x0) * (w - ml - mr);
    let py = |y: f64| h - mb - (y - y0) / (y1 - y0) * (h - mt - mb);
    let mut s = format!(
        "<svg xmlns='http://www.w3.org/2000/svg' width='{w}' height='{h}' font-family='sans-serif' font-size='12'>\n<rect width='100%' height='100%' fill='white'/>\n<text x='{}' y='22' font-size='14' text-anchor='middle'>{}</text>\n",
        (w - mr + ml) / 2.0,
        escape(title)
    );
    for k in 0..=5 {
        let (xv, yv) = (x0 + (x1 - x0) * k as f64 / 5.0, y0 + (y1 - y0) * k as f64 / 5.0);
        let (xp, yp) = (px(xv), py(yv));
        s += &format!(
            "<line x1='{ml}' x2='{}' y1='{yp}' y2='{yp}' stroke='#ddd'/><text x='{}' y='{}' text-anchor='end'>{yv:.2}</text>\n",
            w - mr,
            ml - 6.0,
            yp + 4.0
        );
        s += &format!(
            "<line x1='{xp}' x2='{xp}' y1='{mt}' y2='{}' stroke='#eee'/><text x='{xp}' y='{}' text-anchor='middle'>{xv:.1}</text>\n",
            h - mb,
            h - mb + 16.0
        );
    }
    s +=
        &format!("<text x='{}' y='{}' text-anchor='middle'>{}</text>\n", (w - mr + ml) / 2.0, h - 8.0, escape(x_label));
    s += &format!(
        "<text transform='translate(16,{}) rotate(-90)' text-anchor='middle'>{}</text>\n",
        (h - mb + mt) / 2.0,
        escape(y_label)
    );
    for (i, se) in series.iter().enumerate() {
        let c = COLORS[i % COLORS.len()];
        let path: Vec<String> = se
            .points
            .iter()
            .filter(|p| p.0.is_finite() && p.1.is_finite())
            .map(|&(x, y)| format!("{:.1},{:.1}", px(x), py(y)))
            .collect();
        s += &format!("<polyline fill='none' stroke='{c}' stroke-width='1.5' points='{}'/>\n", path.join(" "));
        for p in &path {
            let (a, b) = p.split_once(',').expect("formatted as x,y");
            s += &format!("<circle cx='{a}' cy='{b}' r='4' fill='{c}'/>\n");
        }
        let ly = mt + 16.0 * i as f64 + 10.0;
        s += &format!(
            "<line x1='{}' x2='{}' y1='{ly}' y2='{ly}' stroke='{c}' stroke-width='2'/><text x='{}' y='{}'>{}</text>\n",
            w - mr + 10.0,
            w - mr + 30.0,
            w - mr + 35.0,
            ly + 4.0,
            escape(&se.name)
        );
    }
    s + "</svg>\n"
}
