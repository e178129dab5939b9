//! Idle CPU of a supervisor and its idle workers: blocking wake-ups must not burn a core.

use std::path::PathBuf;
use std::process::{Command, Stdio};
use std::time::{Duration, Instant};

use anyhow::{Result, anyhow};
use drivingagent_runtime::{Client, ClientSettings};
use drivingagent_schemas::load_stack;

use drivingagent_nn::fixtures::{Kind, StackOpts, ToolDef, write_stack};

pub struct Opts {
    pub out: PathBuf,
    pub data: PathBuf,
    pub seconds: f64,
}

/// utime + stime of a process, in clock ticks.
pub(crate) fn cpu_ticks(pid: u32) -> Result<u64> {
    let stat = std::fs::read_to_string(format!("/proc/{pid}/stat"))?;
    // Fields after the command name (which is in parentheses and may hold spaces).
    let rest = &stat[stat.rfind(')').ok_or_else(|| anyhow!("bad /proc/{pid}/stat"))? + 2..];
    let f: Vec<&str> = rest.split_whitespace().collect();
    Ok(f[11].parse::<u64>()? + f[12].parse::<u64>()?)
}

pub fn run(opts: &Opts) -> Result<()> {
    std::fs::create_dir_all(&opts.data)?;
    let tmp = tempfile::tempdir()?;
    let tools: Vec<ToolDef> = (0..4)
        .map(|i| ToolDef {
            name: format!("idle-{i}"),
            kind: Kind::ReduceSum,
            input_field: format!("x{i}"),
            output_field: format!("y{i}"),
        })
        .collect();
    // Default worker settings: spin 50 µs, then block; heartbeat every 200 ms.
    let path = write_stack(tmp.path(), &format!("idle{}", std::process::id()), &tools, &StackOpts::default())?;
    let exe = std::env::current_exe()?.with_file_name("drivingagent");
    let log = tmp.path().join("up.log");
    let mut sup = Command::new(&exe)
        .arg("up")
        .arg(&path)
        .stdout(Stdio::from(std::fs::File::create(&log)?))
        .stderr(Stdio::null())
        .spawn()?;
    let stack = load_stack(&path, None).map_err(|d| anyhow!("{d}"))?;
    let result = (|| -> Result<String> {
        let mut client = Client::connect(&stack, ClientSettings::default())?;
        client.wait_ready(Duration::from_secs(60))?;
        let mut pids = vec![("supervisor".to_string(), sup.id())];
        for i in 0..4 {
            let h = client.health(i).ok_or_else(|| anyhow!("no health for worker {i}"))?;
            pids.push((format!("worker idle-{i}"), h.pid));
        }
        drop(client);
        std::thread::sleep(Duration::from_millis(500)); // let start-up settle
        let before: Vec<u64> = pids.iter().map(|(_, p)| cpu_ticks(*p)).collect::<Result<_>>()?;
        let t0 = Instant::now();
        std::thread::sleep(Duration::from_secs_f64(opts.seconds));
        let wall = t0.elapsed().as_secs_f64();
        let after: Vec<u64> = pids.iter().map(|(_, p)| cpu_ticks(*p)).collect::<Result<_>>()?;
        // SAFETY: sysconf has no preconditions.
        let hz = unsafe { libc::sysconf(libc::_SC_CLK_TCK) } as f64;
        let mut md = String::from("## Idle CPU: supervisor + 4 idle workers\n\n");
        md += &format!(
            "Command: `drivingagent-bench idle --seconds {}`. The stack is up and ready, no calls are made; CPU time (user + system) from `/proc/<pid>/stat` over {:.1} s of wall time, in % of one core. Workers block on iceoryx2 events and wake every heartbeat (200 ms).\n\n| process | CPU ticks | % of one core |\n|---|---|---|\n",
            opts.seconds, wall
        );
        let mut total = 0.0;
        let mut csv = String::from("process,pid,ticks,percent_of_core\n");
        for (i, (name, pid)) in pids.iter().enumerate() {
            let ticks = after[i] - before[i];
            let pct = ticks as f64 / hz / wall * 100.0;
            total += pct;
            md += &format!("| {name} (pid {pid}) | {ticks} | {pct:.2} |\n");
            csv += &format!("{name},{pid},{ticks},{pct:.4}\n");
        }
        md += &format!(
            "| **total** | | **{total:.2}** |\n\nTarget: < 1 % of one core in total — **{}** (clock tick resolution: {:.2} % over this window).\n",
            if total < 1.0 { "met" } else { "not met" },
            100.0 / hz / wall
        );
        std::fs::write(opts.data.join("idle.csv"), csv)?;
        Ok(md)
    })();
    // SAFETY: signalling our own child.
    unsafe { libc::kill(sup.id() as i32, libc::SIGTERM) };
    let _ = sup.wait();
    let md = result?;
    std::fs::write(opts.out.join("idle.md"), md)?;
    Ok(())
}
